"""A control law's register updates and outputs as straight-line programs, recorded by running them.

A law's methods that take states or registers (:class:`common.controller.ControlLaw`) are arithmetic on
them for a given tick. Called once on :class:`Symbol` values instead of floats, a method records every
operation it makes, in its order: the recording, replayed on floats (``replay`` in
:mod:`scenarios.batch.compiled`), makes the same IEEE operations in the same order, so it gives the
law's own results to the last bit (a matrix read off unit vectors gives them only to rounding: ``K0 (x_1
- x_0) / h`` is not ``(K0 / h) x_1 - (K0 / h) x_0``). A method that does anything else with a value (a
comparison, ``abs``, a numpy call) cannot be recorded: :func:`record` raises :class:`NotRecordableError`, and
the run is left to the single-run engine.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

#: Operation codes: a constant, the four operations, negation.
CONST, ADD, SUB, MUL, DIV, NEG = range(6)


class NotRecordableError(TypeError):
    """A law's method did something with a value other than the four operations and negation."""


class _Tape:
    """The operations recorded so far; slot i < inputs is input i, slot inputs + j is operation j."""

    def __init__(self, inputs: int) -> None:
        self.inputs = inputs
        self.ops: list[tuple[int, int, int, float]] = []

    def push(self, op: int, a: int = 0, b: int = 0, value: float = 0.0) -> Symbol:
        self.ops.append((op, a, b, value))
        return Symbol(self, self.inputs + len(self.ops) - 1)

    def slot(self, value: object) -> int:
        if isinstance(value, Symbol):
            if value.tape is not self:
                raise NotRecordableError("a value from another recording")
            return value.index
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise NotRecordableError(f"an operation with {type(value).__name__}")
        return self.push(CONST, value=float(value)).index


class Symbol:
    """A value in a recording: arithmetic on it is recorded, anything else raises NotRecordableError."""

    __slots__ = ("index", "tape")

    def __init__(self, tape: _Tape, index: int) -> None:
        self.tape, self.index = tape, index

    def _binary(self, op: int, left: object, right: object) -> Symbol:
        tape = self.tape
        return tape.push(op, tape.slot(left), tape.slot(right))

    def __add__(self, other: object) -> Symbol:
        return self._binary(ADD, self, other)

    def __radd__(self, other: object) -> Symbol:
        return self._binary(ADD, other, self)

    def __sub__(self, other: object) -> Symbol:
        return self._binary(SUB, self, other)

    def __rsub__(self, other: object) -> Symbol:
        return self._binary(SUB, other, self)

    def __mul__(self, other: object) -> Symbol:
        return self._binary(MUL, self, other)

    def __rmul__(self, other: object) -> Symbol:
        return self._binary(MUL, other, self)

    def __truediv__(self, other: object) -> Symbol:
        return self._binary(DIV, self, other)

    def __rtruediv__(self, other: object) -> Symbol:
        return self._binary(DIV, other, self)

    def __neg__(self) -> Symbol:
        return self.tape.push(NEG, self.index)

    def __pos__(self) -> Symbol:
        return self

    def __bool__(self) -> bool:
        raise NotRecordableError("a decision on a value")

    def __float__(self) -> float:
        raise NotRecordableError("a conversion of a value")

    def __lt__(self, other: object) -> bool:
        raise NotRecordableError("a comparison of a value")

    __le__ = __gt__ = __ge__ = __lt__
    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Program:
    """A recorded method: its operations and which slots are its outputs."""

    inputs: int
    ops: np.ndarray  # (operations, 3) int64: code, a, b
    values: np.ndarray  # the constants of CONST operations
    outputs: np.ndarray  # slot of each output


def record(function: Callable[..., object], *sizes: int) -> Program:
    """Record a method of vector arguments of the given sizes.

    Parameters
    ----------
    function : callable
        ``function(v_1, ..., v_j)`` returning a float or a tuple of floats.
    *sizes : int
        The length of each argument.

    Returns
    -------
    Program
        The recording.

    Raises
    ------
    NotRecordableError
        When the function does something other than arithmetic with the values.
    """
    tape = _Tape(sum(sizes))
    arguments, at = [], 0
    for size in sizes:
        arguments.append(tuple(Symbol(tape, at + i) for i in range(size)))
        at += size
    try:
        result = function(*arguments)
    except NotRecordableError:
        raise
    except (TypeError, ValueError, AttributeError) as error:  # numpy or math met a symbol
        raise NotRecordableError(str(error)) from error
    outputs = result if isinstance(result, tuple | list) else (result,)
    slots = [tape.slot(value) for value in outputs]
    ops = np.array([op[:3] for op in tape.ops], dtype=np.int64).reshape(-1, 3)
    values = np.array([op[3] for op in tape.ops], dtype=np.float64)
    return Program(tape.inputs, ops, values, np.array(slots, dtype=np.int64))


def pack(programs: Sequence[Program]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Programs side by side, padded: operations, constants, outputs, and (inputs, operations, outputs).

    Parameters
    ----------
    programs : sequence of Program
        The programs.

    Returns
    -------
    (ndarray, ndarray, ndarray, ndarray)
        ``(P, L, 3)``, ``(P, L)``, ``(P, O)`` and ``(P, 3)`` arrays.
    """
    longest = max(1, *(p.values.size for p in programs))
    widest = max(1, *(p.outputs.size for p in programs))
    ops = np.zeros((len(programs), longest, 3), dtype=np.int64)
    values = np.zeros((len(programs), longest))
    outputs = np.zeros((len(programs), widest), dtype=np.int64)
    sizes = np.zeros((len(programs), 3), dtype=np.int64)
    for i, p in enumerate(programs):
        ops[i, : p.values.size] = p.ops
        values[i, : p.values.size] = p.values
        outputs[i, : p.outputs.size] = p.outputs
        sizes[i] = p.inputs, p.values.size, p.outputs.size
    return ops, values, outputs, sizes
