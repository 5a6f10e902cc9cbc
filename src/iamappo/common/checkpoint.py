"""Checkpoints that load without running code: tensors in safetensors, everything else in JSON.

Layout, one directory per checkpoint, named by the training step::

    run_dir/checkpoints/
        step_000000001000/
            tensors.safetensors   every tensor of the state, keyed by its path in the state
            checkpoint.json       format, version, step, sha256 of tensors.safetensors, meta,
                                  and the state's skeleton (placeholders where tensors were)
        .tmp-...                  a save in progress, or the remains of a crashed one; never read

Loading uses only ``json`` and ``safetensors``, never pickle or ``torch.load``: a checkpoint from
an untrusted source can be corrupt, but it cannot run code.

The skeleton is plain JSON except where JSON has no way to say what Python had:

- a tensor becomes ``{"__tensor__": key}``, ``key`` being its name in tensors.safetensors;
- a tuple becomes ``{"__tuple__": [...]}``;
- a dict with a non-str key (an optimizer's ``state`` is keyed by int) or with one of these three
  reserved names as a key becomes ``{"__dict__": [[key, value], ...]}``;
- inf and nan are written as ``Infinity`` and ``NaN``, the extension Python's ``json`` reads back.

``meta`` uses the same encoding, without tensors, so tuples and int keys survive there too.
One process writes to a run directory at a time.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from iamappo.common.errors import CheckpointError, ConfigMismatchError
from iamappo.common.files import fsync_path, sha256_file

FORMAT = "iamappo-checkpoint"
FORMAT_VERSION = 1
TENSORS_FILE = "tensors.safetensors"
JSON_FILE = "checkpoint.json"

_TENSOR, _TUPLE, _DICT = "__tensor__", "__tuple__", "__dict__"
_TAGS = frozenset((_TENSOR, _TUPLE, _DICT))
_STEP_DIR = re.compile(r"step_(\d+)")
_TMP_PREFIX = ".tmp-"

_KeyPath = tuple[str | int, ...]


# ---- skeleton encoding ----
def flatten_state(tree: Any) -> tuple[dict[str, torch.Tensor], Any]:
    """Split ``tree`` into (tensors by key, a JSON-able skeleton with placeholders for them).

    ``tree`` nests dicts (str or int keys), lists, tuples, tensors and JSON scalars (int, float
    including inf/nan, str, bool, None), e.g. ``{"model": m.state_dict(), "optim":
    opt.state_dict(), "rng": torch.get_rng_state()}``. A tensor's key is its path in ``tree``
    joined by '/' (``"optim/state/0/exp_avg"``), with ``#n`` appended should two paths coincide.
    The tensors are returned as they are (same objects, any device); ``json.dumps`` accepts the
    skeleton. Raises TypeError naming the path of a value of any other type.
    """
    tensors: dict[str, torch.Tensor] = {}
    return tensors, _encode(tree, (), tensors, "state")


def unflatten_state(tensors: dict[str, torch.Tensor], skeleton: Any) -> Any:
    """Inverse of :func:`flatten_state`: the tree, with int keys, tuples and ``tensors`` restored.

    Raises CheckpointError if the skeleton is malformed, names a tensor that ``tensors`` lacks
    (or names one twice), or if ``tensors`` holds a tensor the skeleton does not name.
    """
    used: set[str] = set()
    tree = _decode(skeleton, tensors, used)
    unused = sorted(set(tensors) - used)
    if unused:
        raise CheckpointError(
            f"{len(unused)} tensor(s) have no placeholder in the skeleton, e.g. {unused[:3]}"
        )
    return tree


def _where(root: str, path: _KeyPath) -> str:
    return root + "".join(f"[{p!r}]" for p in path)


def _encode(node: Any, path: _KeyPath, tensors: dict[str, torch.Tensor] | None, root: str) -> Any:
    """JSON-able form of ``node``; tensors go into ``tensors`` (None: tensors are an error)."""
    if isinstance(node, torch.Tensor):
        if tensors is None:
            raise TypeError(
                f"{_where(root, path)} is a tensor; {root} must be JSON-able: put tensors in state"
            )
        key = base = "/".join(map(str, path))
        n = 1
        while key in tensors:
            key, n = f"{base}#{n}", n + 1
        tensors[key] = node
        return {_TENSOR: key}
    if isinstance(node, dict):
        for k in node:
            if isinstance(k, bool) or not isinstance(k, (str, int)):
                raise TypeError(
                    f"{_where(root, path)} has key {k!r} of type {type(k).__name__}; "
                    "only str and int keys can be saved"
                )
        items = {k: _encode(v, (*path, k), tensors, root) for k, v in node.items()}
        if all(isinstance(k, str) and k not in _TAGS for k in items):
            return items
        return {_DICT: [[k if isinstance(k, str) else int(k), v] for k, v in items.items()]}
    if isinstance(node, (list, tuple)):
        values = [_encode(v, (*path, i), tensors, root) for i, v in enumerate(node)]
        return {_TUPLE: values} if isinstance(node, tuple) else values
    if node is None or isinstance(node, bool):
        return node
    for kind in (int, float, str):
        if isinstance(node, kind):
            return kind(node)
    raise TypeError(
        f"{_where(root, path)} is a {type(node).__name__}; a checkpoint holds only dicts, lists, "
        "tuples, tensors, int, float, str, bool and None (convert it, e.g. with float() or .item())"
    )


def _decode(node: Any, tensors: dict[str, torch.Tensor], used: set[str]) -> Any:
    if isinstance(node, list):
        return [_decode(v, tensors, used) for v in node]
    if not isinstance(node, dict):
        return node
    tags = _TAGS.intersection(node)
    if not tags:
        return {k: _decode(v, tensors, used) for k, v in node.items()}
    if len(node) != 1:
        raise CheckpointError(f"malformed skeleton: a {sorted(tags)[0]} node with other keys")
    ((tag, value),) = node.items()
    if tag == _TENSOR and isinstance(value, str):
        if value not in tensors:
            raise CheckpointError(f"the skeleton names tensor {value!r}, which is not saved")
        if value in used:
            raise CheckpointError(f"the skeleton names tensor {value!r} twice")
        used.add(value)
        return tensors[value]
    if tag == _TUPLE and isinstance(value, list):
        return tuple(_decode(v, tensors, used) for v in value)
    if tag == _DICT and isinstance(value, list) and all(_is_item(kv) for kv in value):
        return {k: _decode(v, tensors, used) for k, v in value}
    raise CheckpointError(f"malformed skeleton: a {tag} node holding {type(value).__name__}")


def _is_item(kv: Any) -> bool:
    return (
        isinstance(kv, list)
        and len(kv) == 2
        and isinstance(kv[0], (str, int))
        and not isinstance(kv[0], bool)
    )


# ---- files ----
def _step_dirs(root: Path) -> list[Path]:
    """Checkpoint directories under ``root``, by increasing step."""
    if not root.is_dir():
        return []
    found = [(int(m[1]), p) for p in root.iterdir() if (m := _STEP_DIR.fullmatch(p.name))]
    return [p for _, p in sorted(found) if p.is_dir()]


def _discard(path: Path) -> None:
    """Delete a directory, first renaming it out of the ``step_`` namespace."""
    doomed = path.with_name(f"{_TMP_PREFIX}{path.name}-{uuid.uuid4().hex}")
    os.rename(path, doomed)
    shutil.rmtree(doomed)


def save_checkpoint(
    run_dir: str | Path, step: int, state: Any, meta: dict[str, Any], keep: int = 3
) -> Path:
    """Write ``run_dir/checkpoints/step_{step:012d}/`` and return that directory.

    ``state`` is anything :func:`flatten_state` accepts; its tensors are copied to CPU and saved
    in ``tensors.safetensors``. ``meta`` (config, counters, metrics) must be JSON-able in the
    same sense, without tensors. Both are checked before anything is written (TypeError).

    Atomic: the files are written and fsynced in a temporary sibling directory, which is then
    renamed into place, so a ``step_`` directory is always complete. Saving a step that exists
    replaces it: the old directory is renamed aside, the new one renamed in, the old deleted (a
    crash between the two renames leaves that step absent, the other checkpoints intact).
    Afterwards all but the newest ``keep`` checkpoints (by step) are deleted, except that the one
    just written is always kept, and leftovers of crashed saves (``.tmp-*``) are removed.
    """
    if isinstance(step, bool) or not isinstance(step, int) or step < 0:
        raise ValueError(f"step={step!r}: must be an int >= 0")
    if isinstance(keep, bool) or not isinstance(keep, int) or keep < 1:
        raise ValueError(f"keep={keep!r}: must be an int >= 1 (checkpoints to keep)")
    if not isinstance(meta, dict):
        raise TypeError(f"meta must be a dict, got {type(meta).__name__}")
    tensors, skeleton = flatten_state(state)
    document: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "step": step,
        "tensors_sha256": None,
        "meta": _encode(meta, (), None, "meta"),
        "state": skeleton,
    }
    # Own, contiguous CPU storage for each tensor: safetensors refuses views that share memory.
    owned = {
        k: t.detach().to("cpu", memory_format=torch.contiguous_format, copy=True)
        for k, t in tensors.items()
    }

    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:012d}"
    tmp = root / f"{_TMP_PREFIX}{final.name}-{uuid.uuid4().hex}"
    tmp.mkdir()  # not tempfile.mkdtemp, whose mode 0o700 would outlive the rename
    old = tmp.with_name(f"{tmp.name}-old")
    try:
        save_file(owned, tmp / TENSORS_FILE)
        fsync_path(tmp / TENSORS_FILE)
        document["tensors_sha256"] = sha256_file(tmp / TENSORS_FILE)
        with open(tmp / JSON_FILE, "w", encoding="utf-8") as f:
            json.dump(document, f, indent=2)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        fsync_path(tmp)
        if final.exists():
            os.rename(final, old)
        os.rename(tmp, final)
        fsync_path(root)
    except BaseException:
        if old.exists() and not final.exists():
            os.rename(old, final)
        shutil.rmtree(tmp, ignore_errors=True)
        raise

    for entry in root.iterdir():
        if entry.name.startswith(_TMP_PREFIX):
            shutil.rmtree(entry, ignore_errors=True)
    others = [p for p in _step_dirs(root) if p != final]
    for p in others[: max(len(others) - (keep - 1), 0)]:
        _discard(p)
    return final


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint directory with the highest step under ``run_dir/checkpoints``, or None.

    Only ``step_<digits>`` directories count; a save renames its directory to that name only once
    it is complete, so temporary ``.tmp-*`` directories (including crashed saves) are ignored.
    """
    dirs = _step_dirs(Path(run_dir) / "checkpoints")
    return dirs[-1] if dirs else None


def read_document(
    path: Path,
    fmt: str,
    version: int,
    what: str,
    fields: Mapping[str, type | tuple[type, ...]],
    fix: str,
) -> dict[str, Any]:
    """One of our versioned JSON documents, with its ``format``, ``version`` and the types of
    ``fields`` checked; otherwise a CheckpointError naming ``path``, the problem and ``fix``."""
    try:
        document = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} is not valid JSON ({e}), corrupt or truncated: {fix}") from e
    if not isinstance(document, dict) or document.get("format") != fmt:
        raise CheckpointError(f'{path} is not an iamappo {what} (no "format": "{fmt}"): {fix}')
    if document.get("version") != version:
        raise CheckpointError(
            f"{path} has unknown format version {document.get('version')!r}; this code reads "
            f"version {version}: load it with the iamappo version that wrote it"
        )
    for field, kind in fields.items():
        if field not in document or not isinstance(document[field], kind):
            kinds = kind if isinstance(kind, tuple) else (kind,)
            names = " or ".join("null" if k is type(None) else k.__name__ for k in kinds)
            raise CheckpointError(f"{path} lacks a valid {field!r} ({names}): {fix}")
    return document


def load_checkpoint(path: str | Path) -> tuple[Any, dict[str, Any], int]:
    """(state, meta, step) from a checkpoint directory written by :func:`save_checkpoint`.

    Checks the format and version, the sha256 of ``tensors.safetensors``, and that its tensors
    are exactly those the skeleton names. Tensors load on CPU; the caller moves them. Raises
    CheckpointError naming the path and the problem: missing file, invalid JSON, unknown version,
    corrupt tensors (hash mismatch or unreadable), mismatched keys.
    """
    path = Path(path)
    json_path, tensors_path = path / JSON_FILE, path / TENSORS_FILE
    fix = f"delete {path} and resume from an earlier checkpoint"
    if not path.is_dir():
        raise CheckpointError(
            f"{path} is not a checkpoint directory; expected run_dir/checkpoints/step_<step> "
            "(latest_checkpoint(run_dir) finds the newest)"
        )
    for p in (json_path, tensors_path):
        if not p.is_file():
            raise CheckpointError(f"{p} is missing, so the checkpoint is incomplete: {fix}")
    fields = {"step": int, "tensors_sha256": str, "meta": dict}
    document = read_document(json_path, FORMAT, FORMAT_VERSION, "checkpoint", fields, fix)
    if "state" not in document:
        raise CheckpointError(f"{json_path} lacks the 'state' skeleton: {fix}")
    recorded, actual = document["tensors_sha256"], sha256_file(tensors_path)
    if actual != recorded:
        raise CheckpointError(
            f"{tensors_path} is corrupt: its sha256 {actual} is not the {recorded} recorded in "
            f"{JSON_FILE}: {fix}"
        )
    try:
        tensors = load_file(tensors_path, device="cpu")
    except SafetensorError as e:
        raise CheckpointError(
            f"{tensors_path} is corrupt, not readable as safetensors ({e}): {fix}"
        ) from e
    try:
        state = unflatten_state(tensors, document["state"])
        meta = _decode(document["meta"], {}, set())
    except CheckpointError as e:
        raise CheckpointError(f"{json_path} does not match {TENSORS_FILE}: {e}: {fix}") from e
    return state, meta, document["step"]


# ---- compatibility ----
def check_compatible(saved: dict[str, Any], current: dict[str, Any], what: str = "config") -> None:
    """Raise ConfigMismatchError listing every key where ``saved`` and ``current`` differ.

    Nested dicts are compared key by key (reported as ``outer.inner``); other values compare equal
    when ``==`` holds, lists and tuples alike, nan equal to nan, a bool never equal to a number.
    """
    diffs = config_differences(saved, current)
    if diffs:
        lines = "\n".join(f"  {key}: saved {s}, current {c}" for key, s, c in diffs)
        raise ConfigMismatchError(
            f"the current {what} differs from the checkpoint's:\n{lines}\n"
            f"resume with the saved {what}, or start a new run directory"
        )


def config_differences(
    saved: dict[str, Any], current: dict[str, Any], prefix: str = ""
) -> list[tuple[str, str, str]]:
    """Every ``(key, saved, current)`` where the two differ, as :func:`check_compatible`
    compares them (nested keys as ``outer.inner``, values as ``repr``)."""
    out: list[tuple[str, str, str]] = []
    for k in [*saved, *(k for k in current if k not in saved)]:
        key = f"{prefix}{k}"
        if k not in saved or k not in current:
            s, c = (repr(d[k]) if k in d else "<absent>" for d in (saved, current))
            out.append((key, s, c))
        elif isinstance(saved[k], dict) and isinstance(current[k], dict):
            out.extend(config_differences(saved[k], current[k], f"{key}."))
        elif not _same(saved[k], current[k]):
            out.append((key, repr(saved[k]), repr(current[k])))
    return out


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return isinstance(a, bool) == isinstance(b, bool) and a == b
