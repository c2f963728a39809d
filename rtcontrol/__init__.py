"""rtcontrol: real-time controller for a redundantly actuated planar parallel robot."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:
    from rtcontrol.robot import Robot

__all__ = ["Robot", "__version__"]

# RTCONTROL_PURE=1: the per-cycle modules run from their sources even where compiled ones exist
from rtcontrol.compiled import install_pure_finder as _install_pure_finder  # noqa: E402

_install_pure_finder()


def __getattr__(name: str) -> Any:
    # Lazy, so importing a subpackage does not pull in the whole API.
    if name == "Robot":
        from rtcontrol.robot import Robot

        return Robot
    raise AttributeError(name)
