"""Named state and parameters: declarations → NumPy record types the compiled kernels read.

A variant declares its state and scratch as :class:`Var` (name, shape, meaning) and names the
parameters its kernels need beyond its pydantic ``Params`` fields as :class:`Derived`. From these
:class:`Layout` builds one aligned record type per filter instance buffer::

    buffer = record(s = state, p = parameters, w = scratch)

NumPy computes every offset; kernels address ``s.x_tilt``, ``s.P_tilt[i, j]``, ``p.r_mag``,
``w.gain`` by name (numba compiles record fields and their nested arrays to fixed-offset loads:
measured faster than the flat array they replace, since every shape is a compile-time constant).
The parameter record holds every field of the ``Params`` model under its own name, then the
derived values; there is no other list of parameters to keep in step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel


@dataclass(frozen=True)
class Var:
    """One named entry of a state or scratch record."""

    name: str
    shape: int | tuple[int, ...] = ()
    doc: str = ""
    dtype: str = "f8"
    #: shown by ``AttitudeFilter.state()`` (False: internal bookkeeping)
    public: bool = True

    @property
    def numpy_shape(self) -> tuple[int, ...]:
        return (self.shape,) if isinstance(self.shape, int) else tuple(self.shape)


@dataclass(frozen=True)
class Derived:
    """A kernel parameter computed from the ``Params`` fields (e.g. a variance from a std)."""

    name: str
    value: Callable[[BaseModel], float]
    doc: str = ""


def record(entries: Sequence[Var]) -> np.dtype:
    names = [v.name for v in entries]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"duplicate record fields {dup}")
    if not entries:  # numba needs at least one field
        entries = [Var("unused", (), "placeholder", public=False)]
    return np.dtype([(v.name, v.dtype, v.numpy_shape) for v in entries], align=True)


def _param_dtype(annotation) -> str:
    if annotation is bool:
        return "?"
    if annotation is int:
        return "i8"
    return "f8"


def param_vars(params_cls: type[BaseModel], derived: Sequence[Derived]) -> list[Var]:
    """Every field of ``params_cls`` under its own name, then the derived values."""
    out = [Var(name, (), info.description or "", _param_dtype(info.annotation))
           for name, info in params_cls.model_fields.items()]
    return out + [Var(d.name, (), d.doc) for d in derived]


def params_record(params_cls: type[BaseModel], derived: Sequence[Derived] = ()) -> np.dtype:
    """The parameter record of ``params_cls`` (and ``derived``): the ``p`` of a buffer."""
    return record(param_vars(params_cls, derived))


class Layout:
    """The one generated layout of a variant: its buffer's record type and how to fill it."""

    def __init__(self, state: Sequence[Var], work: Sequence[Var],
                 params_cls: type[BaseModel], derived: Sequence[Derived] = ()):
        self.state_vars = tuple(state)
        self.work_vars = tuple(work)
        self.params_cls = params_cls
        self.derived = tuple(derived)
        self.param_vars = tuple(param_vars(params_cls, derived))
        self.state = record(self.state_vars)
        self.params = params_record(params_cls, derived)
        self.work = record(self.work_vars)
        self.buffer = np.dtype([("s", self.state), ("p", self.params), ("w", self.work)],
                               align=True)

    def new_buffer(self, params: BaseModel) -> np.ndarray:
        """A zeroed buffer (one record) with ``params`` packed into its parameter record."""
        buf = np.zeros(1, dtype=self.buffer)
        self.pack(params, buf)
        return buf

    def pack(self, params: BaseModel, buf: np.ndarray) -> None:
        p = buf["p"]
        for name in self.params_cls.model_fields:
            p[name] = getattr(params, name)
        for d in self.derived:
            p[d.name] = d.value(params)

    def unpack_params(self, buf: np.ndarray) -> dict[str, float]:
        """The parameter record as ``{name: value}`` (what the kernels read)."""
        p = buf["p"][0]
        return {v.name: p[v.name].item() for v in self.param_vars}
