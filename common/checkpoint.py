"""Checkpoints that are data, not code.

A checkpoint is a torch zip archive holding only tensors and plain containers
(dict/list/tuple/str/int/float/bool/None), read with `torch.load(weights_only=True)`, so
loading one never runs code. Its top level is

    {"format": "coaegis.<kind>/<version>", "sha256": <hex digest of "state">, "state": ...}

The state's numpy arrays, numpy scalars and deques are written as tagged dicts of plain data
(`encode`) and read back as the very same values (`decode`), so a resumed run continues bit
for bit. Reading checks, in order: the archive (a cut or flipped byte fails its CRC), the
unpickling (anything but data is refused before any of it is built), the format, the digest
(a change the archive's CRCs miss), the tags. Each refusal names the file and what is wrong.

Checkpoints written as plain pickles are turned into this format only by
`coaegis convert-checkpoints` (services/convert_checkpoints.py), which unpickles them.
"""

from __future__ import annotations

import hashlib
import io
import pickle
import re
import struct
import zipfile
from collections import deque
from pathlib import Path

import numpy as np
import torch

from coaegis.common.atomic_io import atomic_write

KINDS = {"learner": 1, "optimiser": 1}  # kind -> the format version this coaegis writes and reads

_ARRAY, _SCALAR, _DEQUE = "__coaegis_ndarray__", "__coaegis_npscalar__", "__coaegis_deque__"
_TAGS = (_ARRAY, _SCALAR, _DEQUE)
_PLAIN_KEYS = (str, int, float, bool, type(None))


class CheckpointError(ValueError):
    """A checkpoint that is not read; the message names the file and why."""


class HoldsObjects(CheckpointError):
    """A whole archive whose pickle holds more than data: a pickled checkpoint, or a trap."""


def convert_command(path: Path) -> str:
    """The command that converts the pickled checkpoints of the run directory `path` lies in."""
    run_dir = path.parent.parent if path.parent.name == "checkpoints" else "RUN_DIR"
    return f"coaegis convert-checkpoints {run_dir}"


def format_name(kind: str) -> str:
    if kind not in KINDS:
        raise ValueError(f"unknown checkpoint kind {kind!r} (one of {sorted(KINDS)})")
    return f"coaegis.{kind}/{KINDS[kind]}"


# --- writing ---------------------------------------------------------------------------------
def save(path: str | Path, kind: str, state: dict) -> None:
    """Write `state` as a `kind` checkpoint at `path`, atomically (the old file or the new one)."""
    encoded = encode(state)
    payload = {"format": format_name(kind), "sha256": digest(encoded), "state": encoded}
    atomic_write(path, lambda f: torch.save(payload, f))


def encode(value, where: str = "state"):
    """`value` with numpy arrays, numpy scalars and deques as tagged dicts of plain data; raises
    TypeError naming the field of anything else that is not a tensor or plain data."""
    if isinstance(value, torch.Tensor):
        if type(value) is not torch.Tensor and not isinstance(value, torch.nn.Parameter):
            raise TypeError(f"{where}: a {type(value).__name__} is not a plain tensor")
        return value.detach().cpu().clone()
    if isinstance(value, np.ndarray):
        return {_ARRAY: _array_fields(value, where)}
    if isinstance(value, np.generic):
        return {_SCALAR: _array_fields(np.asarray(value), where)}
    if isinstance(value, deque):
        return {_DEQUE: {"items": [encode(v, f"{where}[{i}]") for i, v in enumerate(value)],
                         "maxlen": value.maxlen}}
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if type(k) not in _PLAIN_KEYS or k in _TAGS:
                raise TypeError(f"{where}: key {k!r} cannot be a checkpoint's key")
            out[k] = encode(v, f"{where}.{k}")
        return out
    if type(value) is list:
        return [encode(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if type(value) is tuple:  # a named tuple would pickle as its class
        return tuple(encode(v, f"{where}[{i}]") for i, v in enumerate(value))
    if type(value) in _PLAIN_KEYS:  # exact types: a subclass (an enum, say) would pickle as code
        return value
    raise TypeError(f"{where}: a {type(value).__module__}.{type(value).__qualname__} is not checkpoint data")


def _array_fields(a: np.ndarray, where: str) -> dict:
    if a.dtype.hasobject:
        raise TypeError(f"{where}: an array of Python objects is not checkpoint data")
    raw = np.ascontiguousarray(a).tobytes()
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": torch.frombuffer(bytearray(raw), dtype=torch.uint8)
            if raw else torch.zeros(0, dtype=torch.uint8)}


def digest(value) -> str:
    """sha256 over an unambiguous walk of an encoded state: every type, length and byte."""
    h = hashlib.sha256()
    _feed(value, h)
    return h.hexdigest()


def _feed(value, h) -> None:
    def put(tag: bytes, data: bytes = b"") -> None:
        h.update(tag + struct.pack("<Q", len(data)) + data)

    if isinstance(value, torch.Tensor):
        t = value.detach().cpu().contiguous()
        put(b"T", f"{t.dtype}|{list(t.shape)}".encode())
        put(b"D", t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    elif isinstance(value, dict):
        put(b"{", str(len(value)).encode())
        for k, v in value.items():
            _feed(k, h)
            _feed(v, h)
    elif isinstance(value, (list, tuple)):
        put(b"[" if isinstance(value, list) else b"(", str(len(value)).encode())
        for v in value:
            _feed(v, h)
    elif value is None or isinstance(value, bool):
        put(b"b", repr(value).encode())
    elif isinstance(value, int):
        put(b"i", str(value).encode())
    elif isinstance(value, float):
        put(b"f", value.hex().encode())
    elif isinstance(value, str):
        put(b"s", value.encode("utf-8", "surrogatepass"))
    else:
        raise TypeError(f"a {type(value).__name__} is not checkpoint data")


# --- reading ---------------------------------------------------------------------------------
def load(path: str | Path, kind: str) -> dict:
    """The state of the `kind` checkpoint at `path`; raises CheckpointError naming the file and
    what is wrong (unreadable, cut short or corrupted, holding Python objects, another format)."""
    path = Path(path)
    expected = format_name(kind)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the checkpoint ({exc.strerror or exc})") from None
    check_archive(path, raw)
    payload = read_data(path, raw)
    if not isinstance(payload, dict) or "format" not in payload:
        raise CheckpointError(f"{path}: checkpoint format missing: not one this coaegis reads ({expected}); "
                              f"a checkpoint written by an older coaegis is converted by `{convert_command(path)}`")
    if payload["format"] != expected:
        raise CheckpointError(f"{path}: checkpoint format {payload['format']!r} is not one this coaegis reads "
                              f"({expected}); a checkpoint written by an older coaegis is converted by "
                              f"`{convert_command(path)}`, one written by a newer one needs that coaegis")
    state = payload.get("state")
    try:
        ok = isinstance(state, dict) and payload.get("sha256") == digest(state)
    except TypeError:
        ok = False
    if not ok:
        raise CheckpointError(f"{path}: corrupted checkpoint: its state does not match its sha256 digest")
    try:
        return decode(state)
    except (TypeError, ValueError, KeyError) as exc:
        raise CheckpointError(f"{path}: corrupted checkpoint: {exc}") from None


def check_archive(path: Path, raw: bytes) -> None:
    """Refuse a file that is not a whole torch archive: every member's CRC is checked."""
    try:
        with zipfile.ZipFile(io.BytesIO(raw)) as z:
            bad = z.testzip()
    except Exception as exc:  # noqa: BLE001 - zipfile fails in many ways on a damaged archive: say how
        what = "empty" if not raw else f"{len(raw)} bytes"
        raise CheckpointError(f"{path}: truncated or corrupted checkpoint: not a whole torch archive ({what}: "
                              f"{exc})") from None
    if bad is not None:
        raise CheckpointError(f"{path}: corrupted checkpoint: {bad} fails its CRC check")


def read_data(path: Path, raw: bytes):
    """torch.load(weights_only=True): tensors and plain containers, never code."""
    try:
        return torch.load(io.BytesIO(raw), weights_only=True, map_location="cpu")
    except pickle.UnpicklingError as exc:
        raise HoldsObjects(f"refusing {path}: it holds Python objects, not data (torch.load weights_only=True: "
                              f"{unpickler_reason(exc)}); if it was written by an older coaegis and the run "
                              f"directory is yours, `{convert_command(path)}` converts it") from None
    except Exception as exc:  # noqa: BLE001 - torch's reader fails in many ways on a damaged file: say how
        raise CheckpointError(f"{path}: corrupted checkpoint: {type(exc).__name__}: {first_line(exc)}") from None


def unpickler_reason(exc: Exception) -> str:
    """The one line of torch's weights-only error that says what was refused."""
    text = str(exc)
    m = re.search(r"WeightsUnpickler error: ([^\n]*?)(?: was not an allowed global by default[^\n]*)?$", text, re.M)
    return m.group(1).strip() if m else first_line(exc)


def first_line(exc: Exception) -> str:
    lines = [s.strip() for s in str(exc).splitlines() if s.strip()]
    return lines[0] if lines else type(exc).__name__


def decode(value):
    """The inverse of `encode`."""
    if isinstance(value, dict):
        if len(value) == 1 and next(iter(value)) in _TAGS:
            (tag, fields), = value.items()
            if tag == _DEQUE:
                return deque([decode(v) for v in fields["items"]], maxlen=fields["maxlen"])
            a = _array_from(fields)
            return a if tag == _ARRAY else a[()]
        return {k: decode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [decode(v) for v in value]
    if isinstance(value, tuple):
        return tuple(decode(v) for v in value)
    return value


def _array_from(fields: dict) -> np.ndarray:
    dtype = np.dtype(fields["dtype"])
    if dtype.hasobject:
        raise ValueError(f"an array of dtype {fields['dtype']!r} holds Python objects")
    shape = tuple(int(n) for n in fields["shape"])
    data = fields["data"]
    if not isinstance(data, torch.Tensor) or data.dtype != torch.uint8 or data.dim() != 1:
        raise ValueError("an array's data is not a byte tensor")
    raw = data.numpy().tobytes()
    if len(raw) != dtype.itemsize * int(np.prod(shape, dtype=np.int64)):
        raise ValueError(f"an array of {shape} {dtype} holds {len(raw)} bytes")
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def kind_of(path: str | Path) -> str:
    """The kind of a run directory's checkpoint by its name: learner.pt, optimiser[-vN].pt."""
    name = Path(path).name
    if name == "learner.pt":
        return "learner"
    if re.fullmatch(r"optimiser(-v\d+)?\.pt", name):
        return "optimiser"
    raise CheckpointError(f"{path}: not a checkpoint name coaegis writes (learner.pt, optimiser.pt, optimiser-vN.pt)")


def run_checkpoints(run_dir: str | Path) -> list[Path]:
    return sorted(Path(run_dir, "checkpoints").glob("*.pt"))


def check_run_dir(run_dir: str | Path) -> None:
    """Read every checkpoint of a run directory; raises CheckpointError at the first one refused."""
    for path in run_checkpoints(run_dir):
        load(path, kind_of(path))
