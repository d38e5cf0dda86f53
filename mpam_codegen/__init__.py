"""mpam_codegen: small, fast, verified C for the static model of miniaturized McKibben actuators.

Stages, each a subpackage that imports only the ones before it (docs/architecture.md):
spec -> physics -> targets -> tiers -> emit -> check -> pipeline -> reports -> cli.
"""
from .physics.model import Model
from .spec import Scene, SceneError, load, shipped  # noqa: F401
from .version import __version__  # noqa: F401


def forward(scene, p):
    """Forward map and Jacobian of a scene (object, path or shipped name) at pressures ``p``."""
    return Model(scene if isinstance(scene, Scene) else load(scene)).forward(p)


def inverse(scene, dl):
    """Lowest pressure giving displacement ``dl`` (NaN where unreachable)."""
    return Model(scene if isinstance(scene, Scene) else load(scene)).inverse(dl)
