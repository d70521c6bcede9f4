"""The replay files of gsctl 0.2.0 and before, read without running their code.

Those versions pickled the replay memory with torch.save: checkpoints/replay.pt (with
`chunks` naming replay/items-F-L-TOKEN.pt, or, before 0.2.0, holding the transitions
itself) and replay.prev.pt. `read_legacy_file` carries out such a file's pickle opcodes
itself: it builds plain containers and numeric numpy arrays and refuses every other
object, calling nothing the file names. `check_legacy` and `check_item` then check the
memory and its transitions field by field (gsctl.train.replay_files reads them on).
"""

from __future__ import annotations

import dataclasses
import math
import pickletools
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from gsctl.core.errors import one_line
from gsctl.train.checkpoints import CheckpointError

_ITEM_KEYS = ("color", "height", "action", "reward", "next_color", "next_height", "done")


def _clause(value: Any) -> str:
    """`value` as text for a one-line message: whitespace runs made one space, cut short."""
    return " ".join(str(value).split())[:120]


class _Refused(Exception):
    """A pickle that holds or calls something other than numpy arrays and plain data."""


@dataclasses.dataclass(frozen=True)
class _Global:
    """A name an old replay file may refer to: one of _GLOBALS' values."""

    name: str


_GLOBALS = {
    ("numpy", "ndarray"): _Global("ndarray"),
    ("numpy", "dtype"): _Global("dtype"),
    ("numpy._core.multiarray", "_reconstruct"): _Global("_reconstruct"),
    ("numpy.core.multiarray", "_reconstruct"): _Global("_reconstruct"),
    ("numpy._core.multiarray", "scalar"): _Global("scalar"),
    ("numpy.core.multiarray", "scalar"): _Global("scalar"),
    ("_codecs", "encode"): _Global("encode"),
    ("__builtin__", "bytes"): _Global("bytes"),
    ("builtins", "bytes"): _Global("bytes"),
}
"""What numpy arrays, dtypes and scalars pickle to (under numpy 2 and numpy 1 module
names), and protocol 2's bytes (`_codecs.encode(text, "latin1")`, `bytes()` when empty):
all an old replay file names. Nothing named is imported or called; _reduce builds each."""


_PUSHED = {
    "NONE": None,
    "NEWTRUE": True,
    "NEWFALSE": False,
}
_VALUES = {
    *("INT", "BININT", "BININT1", "BININT2", "LONG", "LONG1", "LONG4", "FLOAT", "BINFLOAT"),
    *("UNICODE", "BINUNICODE", "SHORT_BINUNICODE", "BINUNICODE8"),
    *("BINBYTES", "SHORT_BINBYTES", "BINBYTES8"),
}
"""Opcodes that push their own argument (a number, a string, bytes)."""


def _numeric_dtype(value: str | np.dtype) -> np.dtype:
    """`value` (a dtype or numpy's code for one, "f2") as a dtype of booleans or numbers,
    never of objects, strings or records."""
    dtype = value if isinstance(value, np.dtype) else np.dtype(str(value))
    if dtype.kind not in "biuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise _Refused(f"it holds an array of dtype {dtype}")
    return dtype


def _reduce(function: _Global, args: Any) -> Any:
    """What numpy's pickling calls `function(*args)` for, built from checked plain values."""
    if not isinstance(args, tuple):
        raise _Refused("a call without an argument tuple")
    if function.name == "_reconstruct" and args == (_GLOBALS[("numpy", "ndarray")], (0,), b"b"):
        return np.empty(0, dtype=np.int8)  # numpy's BUILD (ndarray.__setstate__) fills it in
    if function.name == "dtype" and len(args) == 3 and isinstance(args[0], str):
        return _numeric_dtype(args[0])
    if function.name == "scalar" and len(args) == 2 and isinstance(args[0], np.dtype):
        if not isinstance(args[1], bytes):
            raise _Refused("a numpy scalar that is not of bytes")
        dtype = _numeric_dtype(args[0])
        if len(args[1]) != dtype.itemsize:
            raise _Refused("a numpy scalar of the wrong size")
        return np.frombuffer(args[1], dtype=dtype, count=1)[0]
    if function.name == "encode" and len(args) == 2 and isinstance(args[0], str):
        if args[1] not in ("latin1", "latin-1"):
            raise _Refused(f"_codecs.encode with {args[1]!r}")
        return args[0].encode("latin-1")
    if function.name == "bytes" and args == ():
        return b""
    raise _Refused(f"a call of {function.name} that numpy does not make")


def _build(target: Any, state: Any) -> None:
    """Set an array's content from numpy's pickled state, or check a dtype's."""
    if isinstance(target, np.dtype):
        # (version, byte order, subarray, names, fields, elsize, alignment, flags[, metadata])
        if not (isinstance(state, tuple) and len(state) >= 8 and state[2:5] == (None,) * 3):
            raise _Refused("a dtype state that numpy does not write")
        if state[1] not in ("<", "|", "=") and target.itemsize > 1:
            raise _Refused("a big-endian array")
        return
    if not isinstance(target, np.ndarray) or target.shape != (0,) or target.dtype != np.int8:
        raise _Refused(f"it sets the state of a {type(target).__name__}")
    if not (isinstance(state, tuple) and len(state) == 5 and state[0] == 1):
        raise _Refused("an array state that numpy does not write")
    _, shape, dtype, fortran, data = state
    if not (
        isinstance(shape, tuple)
        and all(type(n) is int and n >= 0 for n in shape)
        and isinstance(dtype, np.dtype)
        and isinstance(fortran, bool)
        and isinstance(data, bytes)
    ):
        raise _Refused("an array state that numpy does not write")
    _numeric_dtype(dtype)
    if len(data) != math.prod(shape) * dtype.itemsize:
        raise _Refused(f"array data of {len(data)} bytes for shape {shape} of {dtype}")
    target.__setstate__(state)


def _read_pickle(data: bytes) -> Any:
    """The value of a pickle of plain containers, numbers, strings and numeric numpy arrays.

    The pickle's opcodes are read with pickletools (a disassembler, which runs nothing) and
    carried out here: containers and literals, the memo, and the numpy calls of _GLOBALS,
    built by _reduce. Any other name, a persistent id (a torch tensor) or an opcode that
    such a pickle has no use for is refused before anything is built from it.

    Raises:
        _Refused: the pickle holds or calls something else.
        ValueError: a damaged pickle.
    """
    stack: list[Any] = []
    marks: list[list[Any]] = []
    memo: dict[int, Any] = {}

    def marked() -> list[Any]:
        nonlocal stack
        items, stack = stack, marks.pop()
        return items

    for opcode, arg, _ in pickletools.genops(data):
        name = opcode.name
        if name in ("PROTO", "FRAME"):
            continue
        if name == "STOP":
            if len(stack) != 1 or marks:
                raise ValueError("a pickle that does not end with one value")
            return stack.pop()
        if name in _PUSHED:
            stack.append(_PUSHED[name])
        elif name in _VALUES:
            stack.append(arg)
        elif name == "MARK":
            marks.append(stack)
            stack = []
        elif name in ("EMPTY_DICT", "EMPTY_LIST", "EMPTY_TUPLE"):
            stack.append({"EMPTY_DICT": {}, "EMPTY_LIST": [], "EMPTY_TUPLE": ()}[name])
        elif name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            count = int(name[-1])
            if len(stack) < count:
                raise ValueError("stack underflow")
            stack[-count:] = [tuple(stack[-count:])]
        elif name in ("TUPLE", "LIST"):
            items = marked()
            stack.append(tuple(items) if name == "TUPLE" else items)
        elif name == "DICT":
            items = marked()
            stack.append(dict(zip(items[::2], items[1::2], strict=True)))
        elif name in ("APPEND", "APPENDS"):
            items = [stack.pop()] if name == "APPEND" else marked()
            if not isinstance(stack[-1], list):
                raise _Refused("it appends to something other than a list")
            stack[-1].extend(items)
        elif name in ("SETITEM", "SETITEMS"):
            items = stack[-2:] if name == "SETITEM" else marked()
            if name == "SETITEM":
                del stack[-2:]
            if not isinstance(stack[-1], dict):
                raise _Refused("it sets items of something other than a dict")
            stack[-1].update(zip(items[::2], items[1::2], strict=True))
        elif name in ("PUT", "BINPUT", "LONG_BINPUT"):
            memo[arg] = stack[-1]
        elif name == "MEMOIZE":
            memo[len(memo)] = stack[-1]
        elif name in ("GET", "BINGET", "LONG_BINGET"):
            stack.append(memo[arg])
        elif name in ("GLOBAL", "STACK_GLOBAL"):
            if name == "GLOBAL":
                module, _, attribute = arg.partition(" ")
            else:
                module, attribute = stack.pop(-2), stack.pop()
            found = _GLOBALS.get((module, attribute))
            if found is None:
                raise _Refused(f"it calls {_clause(module)}.{_clause(attribute)}")
            stack.append(found)
        elif name == "REDUCE":
            args = stack.pop()
            if not isinstance(stack[-1], _Global):
                raise _Refused("it calls something that is not a name")
            stack[-1] = _reduce(stack[-1], args)
        elif name == "BUILD":
            state = stack.pop()
            _build(stack[-1], state)
        elif name in ("POP", "DUP", "POP_MARK"):
            if name == "POP":
                stack.pop()
            elif name == "DUP":
                stack.append(stack[-1])
            else:
                marked()
        elif name in ("PERSID", "BINPERSID"):
            raise _Refused("it holds a torch tensor")
        else:
            raise _Refused(f"pickle opcode {name}")
    raise ValueError("a pickle without STOP")


def _check_plain(value: Any) -> None:
    """Refuse anything but plain containers, numbers, strings and numeric numpy data."""
    pending, seen = [value], set()
    while pending:
        value = pending.pop()
        if isinstance(value, dict | list | tuple):
            if id(value) in seen:  # shared, or a container that holds itself
                continue
            seen.add(id(value))
        if isinstance(value, dict):
            pending.extend(value.keys())
            pending.extend(value.values())
        elif isinstance(value, list | tuple):
            pending.extend(value)
        elif isinstance(value, np.ndarray | np.generic):
            _numeric_dtype(value.dtype)
        elif value is not None and not isinstance(value, bool | int | float | str | bytes):
            raise _Refused(f"it holds a {type(value).__name__}")


def read_legacy_file(path: Path, empty_hint: str) -> Any:
    """The plain data in a torch.save file of gsctl 0.2.0 or before, without running its code.

    torch.load(weights_only=True) cannot read these files: they are pickled with protocol 4,
    whose framing its unpickler does not support. So the pickle is taken from the torch
    archive and read by _read_pickle, which builds plain data and numeric numpy arrays only.

    Raises:
        CheckpointError: not a torch archive, or a pickle that holds or calls anything else.
    """
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [name for name in archive.namelist() if name.endswith("/data.pkl")]
            if len(pickles) != 1:
                raise CheckpointError(f"{path}: not a replay file of gsctl 0.2.0 (no data.pkl)")
            data = archive.read(pickles[0])
    except CheckpointError:
        raise
    except Exception as exc:  # not a zip archive, or a damaged one
        raise CheckpointError(
            f"{path}: not a replay file of gsctl 0.2.0 (expected a torch.save archive; "
            f"{one_line(exc)})"
        ) from None
    try:
        value = _read_pickle(data)
        _check_plain(value)
    except _Refused as exc:
        raise CheckpointError(
            f"{path}: refused, a replay file may hold only numpy arrays and plain data "
            f"({exc}; {empty_hint})"
        ) from None
    except Exception as exc:  # a damaged pickle
        raise CheckpointError(
            f"{path}: not a readable replay file of gsctl 0.2.0 ({one_line(exc)}; {empty_hint})"
        ) from None
    return value


def check_legacy(path: Path, data: Any) -> dict[str, Any]:
    """The replay state of an old replay.pt, its layout checked; `added` filled in for files
    written before it existed (their items are numbered from 0, as the memory does)."""
    state = data.get("replay") if isinstance(data, dict) else None
    if not isinstance(state, dict) or not isinstance(data.get("episode"), int):
        raise CheckpointError(f"{path}: not a replay file (no 'episode' and 'replay' entries)")
    for key in ("capacity", "alpha", "eps", "priorities", "position", "rng"):
        if key not in state:
            raise CheckpointError(f"{path}: replay memory without {key!r}")
    if "chunks" not in state and "items" not in state:
        raise CheckpointError(f"{path}: replay memory without 'chunks' or 'items'")
    state = dict(state)
    try:
        priorities = np.asarray(state["priorities"])
    except ValueError:  # a ragged list
        priorities = np.zeros(0, dtype=object)
    if priorities.ndim != 1 or priorities.dtype.kind not in "fiu":
        raise CheckpointError(f"{path}: 'priorities' is not an array of numbers")
    state["priorities"] = priorities.astype(np.float64)
    state.setdefault("added", priorities.size)
    for key in ("capacity", "position", "added"):
        if not isinstance(state[key], int | np.integer):
            raise CheckpointError(f"{path}: {key!r} is not an integer")
        state[key] = int(state[key])
    for key in ("alpha", "eps"):
        if not isinstance(state[key], int | float | np.integer | np.floating):
            raise CheckpointError(f"{path}: {key!r} is not a number")
        state[key] = float(state[key])
    if "token" in data and not isinstance(data["token"], str):
        raise CheckpointError(f"{path}: 'token' is not a string")
    return state


def check_item(path: Path, item: Any) -> None:
    """Refuse an old file's transition that is not the dict of arrays and numbers it was
    (one without `success` gets None)."""
    if not isinstance(item, dict) or any(key not in item for key in _ITEM_KEYS):
        raise CheckpointError(f"{path}: a transition is not a dict with {', '.join(_ITEM_KEYS)}")
    for key in ("color", "next_color"):
        color = item[key]
        if not isinstance(color, np.ndarray) or color.dtype != np.uint8 or color.ndim != 3:
            raise CheckpointError(f"{path}: a transition's {key!r} is not an (H, W, 3) uint8 array")
    for key in ("height", "next_height"):
        height = item[key]
        if not isinstance(height, np.ndarray) or height.dtype.kind != "f" or height.ndim != 2:
            raise CheckpointError(f"{path}: a transition's {key!r} is not an (H, W) float array")
    action = item["action"]
    if not (
        isinstance(action, list | tuple)
        and len(action) == 4
        and all(isinstance(v, int | np.integer) for v in action)
    ):
        raise CheckpointError(f"{path}: a transition's 'action' is not 4 integers")
    if not isinstance(item["reward"], int | float | np.integer | np.floating):
        raise CheckpointError(f"{path}: a transition's 'reward' is not a number")
    if not isinstance(item["done"], bool | np.bool_) or not (
        item.get("success") is None or isinstance(item["success"], bool | np.bool_)
    ):
        raise CheckpointError(f"{path}: a transition's 'done' or 'success' is not a boolean")
    item.setdefault("success", None)  # a transition of before the field: derived from reward
