"""Pickling of frozen dataclasses that also run compiled.

A frozen dataclass compiled by mypyc cannot be unpickled the default way (pickle restores the
fields with setattr, which the frozen class refuses), yet the robot's parameters are sent to the
trajectory checker's process. `reduce_fields` rebuilds the object through its constructor instead,
which works compiled and pure alike and runs the constructor's own validation again.
"""

from __future__ import annotations

from dataclasses import fields
from typing import Any


def reduce_fields(obj: Any) -> tuple[Any, tuple[Any, ...]]:
    """`__reduce__` of a dataclass whose every field is an __init__ argument."""
    return type(obj), tuple(getattr(obj, f.name) for f in fields(obj))
