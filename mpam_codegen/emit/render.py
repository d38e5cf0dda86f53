"""The Jinja2 environment every C file is rendered with (templates in ``templates/*.j2``).

Templates get plain data: numbers already formatted, C literals already exact
(:func:`~mpam_codegen.emit.casadi_c.c_literal`), names; they hold every C
statement and every comment the generator writes, with ``{% if %}`` and
``{% for %}`` for what depends on the scene.  A missing variable is an error
(``StrictUndefined``), never an empty string in the C.
"""
from __future__ import annotations

from functools import lru_cache

from jinja2 import Environment, PackageLoader, StrictUndefined

from mpam_codegen.spec import contract


@lru_cache(maxsize=1)
def environment() -> Environment:
    env = Environment(
        loader=PackageLoader("mpam_codegen.emit", "templates"),
        undefined=StrictUndefined,
        keep_trailing_newline=True,
        trim_blocks=True,
        lstrip_blocks=True,
        autoescape=False,
    )
    env.globals["status"] = contract.STATUS  # the one table of status codes (spec/contract.py)
    return env


def render(template: str, **context) -> str:
    """The text of ``templates/<template>`` for ``context``."""
    return environment().get_template(template).render(**context)
