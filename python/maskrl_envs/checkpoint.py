"""A maskrl run's checkpoint as per-task state dicts.

`maskrl export RUN_DIR` writes the evaluated policy's weights (what the evaluator acts with:
effective weights ``W ⊙ M`` of a mask method, unpacked from the bits of binary masks; a plain
network's parameters; Progress & Compress's knowledge base) as one safetensors file; this
module reads it with numpy alone, or runs the export itself when given a run folder.
"""

from __future__ import annotations

import json
import os
import shutil
import struct
import subprocess
import tempfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

FORMAT = "maskrl.state_dicts"
FORMAT_VERSION = "1"

_DTYPES = {
    "F64": "<f8",
    "F32": "<f4",
    "F16": "<f2",
    "I64": "<i8",
    "I32": "<i4",
    "I16": "<i2",
    "I8": "i1",
    "U8": "u1",
    "BOOL": "?",
}


def read_safetensors(path: Union[str, os.PathLike]) -> tuple[dict, dict]:
    """The tensors (numpy arrays, by name) and the `__metadata__` of a safetensors file."""
    data = Path(path).read_bytes()
    if len(data) < 8:
        raise ValueError(f"{path}: {len(data)} bytes, shorter than a safetensors header")
    (n,) = struct.unpack("<Q", data[:8])
    if 8 + n > len(data):
        raise ValueError(f"{path}: the header claims {n} bytes, the file has {len(data) - 8}")
    header = json.loads(data[8 : 8 + n])
    metadata = header.pop("__metadata__", {}) or {}
    base = 8 + n
    tensors = {}
    for name, info in header.items():
        dtype = _DTYPES.get(info["dtype"])
        if dtype is None:
            raise ValueError(f"{path}: tensor {name}: unsupported dtype {info['dtype']}")
        begin, end = info["data_offsets"]
        shape = tuple(info["shape"])
        count = int(np.prod(shape, dtype=np.int64))
        if base + end > len(data) or (end - begin) != count * np.dtype(dtype).itemsize:
            raise ValueError(f"{path}: tensor {name}: offsets {begin}..{end} do not fit {shape}")
        array = np.frombuffer(data, dtype=dtype, count=count, offset=base + begin)
        tensors[name] = array.reshape(shape).copy()
    return tensors, metadata


@dataclass
class Export:
    """What `maskrl export` wrote, read back."""

    run_id: str
    method: str
    curriculum: str
    #: ``"effective"`` (masked layers' ``W ⊙ M``, no biases) or ``"plain"`` (parameters).
    form: str
    global_step: int
    #: task → OrderedDict(name → array), in the network's layer order.
    state_dicts: dict = field(default_factory=dict)
    #: The observation statistics inputs are standardised with (CW10), else None.
    normaliser: Optional[dict] = None


def _maskrl(maskrl: Optional[str]) -> str:
    found = maskrl or os.environ.get("MASKRL_BIN") or shutil.which("maskrl")
    if not found:
        raise FileNotFoundError(
            "the maskrl binary is needed to export a run folder: pass maskrl=PATH, set "
            "MASKRL_BIN, or put it on PATH (cargo build --release -p cli)"
        )
    return found


def load_export(
    path: Union[str, os.PathLike],
    *,
    tasks: Optional[Sequence[int]] = None,
    maskrl: Optional[str] = None,
    as_torch: bool = False,
) -> Export:
    """Reads an export file, or exports run folder `path` first (with the maskrl binary).

    `tasks` selects tasks (default every exported task); `as_torch` makes the tensors
    ``torch.Tensor`` (needs PyTorch), ready for ``module.load_state_dict``.
    """
    path = Path(path)
    if path.is_dir():
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "state_dicts.safetensors"
            cmd = [_maskrl(maskrl), "export", str(path), "--out", str(out)]
            if tasks is not None:
                cmd += ["--tasks", ",".join(str(int(k)) for k in tasks)]
            done = subprocess.run(cmd, capture_output=True, text=True)
            if done.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stderr.strip()}")
            tensors, meta = read_safetensors(out)
    else:
        tensors, meta = read_safetensors(path)
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: format {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ValueError(
            f"{path}: format_version {meta.get('format_version')!r}, this reader knows "
            f"{FORMAT_VERSION!r}"
        )
    names = json.loads(meta["names"])
    exported = json.loads(meta["tasks"])
    wanted = exported if tasks is None else [int(k) for k in tasks]
    missing = [k for k in wanted if k not in exported]
    if missing:
        raise KeyError(f"tasks {missing} are not in the export (it holds {exported})")
    convert = _torch_converter() if as_torch else (lambda a: a)
    state_dicts = {
        k: OrderedDict((name, convert(tensors[f"task{k}.{name}"])) for name in names)
        for k in wanted
    }
    return Export(
        run_id=meta["run_id"],
        method=meta["method"],
        curriculum=meta["curriculum"],
        form=meta["form"],
        global_step=int(meta["global_step"]),
        state_dicts=state_dicts,
        normaliser=json.loads(meta["normaliser"]) if "normaliser" in meta else None,
    )


def load_state_dicts(
    path: Union[str, os.PathLike],
    *,
    tasks: Optional[Sequence[int]] = None,
    maskrl: Optional[str] = None,
    as_torch: bool = False,
) -> dict:
    """task → OrderedDict(name → weights) of a run folder or an export file (`load_export`)."""
    return load_export(path, tasks=tasks, maskrl=maskrl, as_torch=as_torch).state_dicts


def _torch_converter():
    try:
        import torch
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("as_torch=True needs PyTorch (pip install torch)") from e
    return lambda a: torch.from_numpy(np.ascontiguousarray(a))
