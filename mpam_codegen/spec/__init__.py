"""The ground floor: what the user wrote (scene kinds and their validator), fields, reals, the C contract."""
from .effector import DEFAULT_PHASES, EffectorOutputs, EffectorScene, is_effector_data  # noqa: F401
from .files import load, shipped  # noqa: F401
from .scene import (C_KEYWORDS, DEFAULT_MCU, FIELDS, MCUS, MODELS, P_MAX_BOUND, REALS, TIERS,  # noqa: F401
                    Actuator, Outputs, Range, Scene, SceneError, Target)
from . import contract  # noqa: F401
