"""The one record of what a stage wrote: every stage's output, pi_f and evaluation included.

Layout, in the stage's directory::

    stage_dir/
        artifact.json        the record (below), written last
        weights.safetensors  a network's state dict, for stages that train one
        ...                  any other file the record lists (metrics.json, report.md)

``artifact.json`` holds: ``format`` and ``version``; ``stage`` (teacher, distill, imitate,
finetune, evaluate, report); ``kind`` (actor, division_policy, metrics, report); ``network``
(what rebuilds the network, or null); ``env`` (the FMAConfig dict, or null); ``config`` (the
stage's config dict); ``upstream`` (the :meth:`Artifact.identity` of each artifact it was built
from, by name); ``files`` (the sha256 of every file it wrote, by name); ``info`` (the stage's
own report: held-out losses, agreement, wall time).

Every file is written beside its final name and moved there with ``os.replace``, the record
last, so a crash leaves a record whose hashes do not match, which :func:`read_artifact` refuses:
a torn artifact is never loaded. Reading uses ``json`` and ``safetensors`` only, so an artifact
from an untrusted source can be refused but never runs code.

Nor can it make the loader allocate more than it should: :meth:`Artifact.module` reads the
safetensors header (8 bytes of little-endian length, then JSON with every tensor's dtype and
shape) before the weights, caps every size at :data:`MAX_DIM`, :data:`MAX_LAYERS` and
:data:`MAX_PARAMS`, and compares the shapes the recorded network implies (the network built on
torch's ``meta`` device, which allocates nothing) with the header before it builds the network.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, TypeVar

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors

from iamappo.common.checkpoint import read_document
from iamappo.common.errors import CheckpointError
from iamappo.common.files import sha256_bytes, write_atomic

FORMAT = "iamappo-artifact"
FORMAT_VERSION = 1
RECORD = "artifact.json"
WEIGHTS = "weights.safetensors"
KINDS = ("actor", "division_policy", "metrics", "report")

MAX_DIM = 1 << 16
"""The largest size of any tensor dimension in a weights file, and of any number in a recorded
network spec (65,536). The package's networks are 64 units wide (16 in ``smoke``) on 34 to 47
input features; 65,536 leaves room for far larger tasks, while a record that declares a
10^6-wide layer (4 TB of float32 weights for a 10^6 x 10^6 matrix) is refused before anything
is built."""
MAX_LAYERS = 64
"""The most entries in any list of a network spec (``hidden_sizes``): the package's networks
have 2 or 3 hidden layers; the cap keeps building the spec's shapes on the meta device cheap."""
MAX_PARAMS = 1 << 26
"""The most numbers (67,108,864) in all tensors of one network: 256 MiB as float32, 512 MiB as
float64; the default actor holds about 7,000."""
MAX_HEADER_BYTES = 1 << 20
"""The largest safetensors header read (1 MiB): about 100 bytes per tensor, so room for some
10,000 tensors; the package's networks have fewer than 20."""
SAFETENSORS_DTYPES = {
    torch.float64: "F64",
    torch.float32: "F32",
    torch.float16: "F16",
    torch.bfloat16: "BF16",
    torch.int64: "I64",
    torch.int32: "I32",
    torch.int16: "I16",
    torch.int8: "I8",
    torch.uint8: "U8",
    torch.bool: "BOOL",
}
"""safetensors' name of each dtype a state dict may hold."""

_FIELDS: dict[str, type | tuple[type, ...]] = {
    "stage": str,
    "kind": str,
    "network": (dict, type(None)),
    "env": (dict, type(None)),
    "config": dict,
    "upstream": dict,
    "files": dict,
    "info": dict,
}


@dataclasses.dataclass(frozen=True)
class Artifact:
    """A stage's output as its ``artifact.json`` records it (checked by :func:`read_artifact`)."""

    path: Path  # the stage directory
    stage: str
    kind: str
    network: dict[str, Any] | None
    env: dict[str, Any] | None
    config: dict[str, Any]
    upstream: dict[str, dict[str, Any]]
    files: dict[str, str]  # file name -> sha256
    info: dict[str, Any]

    def identity(self) -> dict[str, Any]:
        """What a downstream stage records of this artifact: stage, kind and file hashes.

        The path is not part of it, so a run directory can be moved.
        """
        return {"stage": self.stage, "kind": self.kind, "files": dict(self.files)}

    def read(self, name: str) -> bytes:
        """The bytes of listed file ``name``, checked against the recorded sha256."""
        if name not in self.files:
            raise CheckpointError(f"{self.path / RECORD} lists no file {name!r}: {_REDO}")
        path = self.path / name
        if not path.is_file():
            raise CheckpointError(f"{path} is missing, so the artifact is incomplete: {_REDO}")
        data = path.read_bytes()
        if sha256_bytes(data) != self.files[name]:
            raise CheckpointError(
                f"{path} is corrupt or from another run: its sha256 {sha256_bytes(data)} is not "
                f"the {self.files[name]} recorded in {RECORD}; {_REDO}"
            )
        return data

    def tensors(self, name: str = WEIGHTS) -> dict[str, torch.Tensor]:
        """A listed safetensors file's tensors (CPU), checked against the recorded sha256."""
        try:
            return load_tensors(self.read(name))
        except SafetensorError as err:
            raise CheckpointError(
                f"{self.path / name} is not readable as safetensors ({err}): {_REDO}"
            ) from err

    def header(self, name: str = WEIGHTS) -> dict[str, tuple[str, tuple[int, ...]]]:
        """``{tensor name: (dtype, shape)}`` of listed safetensors file ``name``, from its header
        alone (its first bytes; the data is not read, nor is the sha256 checked: :meth:`tensors`
        does both).

        Raises CheckpointError naming the file if the header is malformed, longer than
        :data:`MAX_HEADER_BYTES`, or declares a dimension above :data:`MAX_DIM` or more than
        :data:`MAX_PARAMS` numbers in all.
        """
        if name not in self.files:
            raise CheckpointError(f"{self.path / RECORD} lists no file {name!r}: {_REDO}")
        path = self.path / name
        try:
            with path.open("rb") as f:
                length = int.from_bytes(f.read(8), "little")
                size = path.stat().st_size
                if length > min(MAX_HEADER_BYTES, size - 8):
                    raise CheckpointError(
                        f"{path} declares a safetensors header of {length} bytes (the file has "
                        f"{size}, the limit is MAX_HEADER_BYTES={MAX_HEADER_BYTES}): {_REDO}"
                    )
                text = f.read(length)
        except FileNotFoundError as err:
            raise CheckpointError(
                f"{path} is missing, so the artifact is incomplete: {_REDO}"
            ) from err
        try:
            entries = json.loads(text)
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise CheckpointError(
                f"{path}: its safetensors header is not valid JSON: {_REDO}"
            ) from err
        if not isinstance(entries, dict):
            raise CheckpointError(f"{path}: its safetensors header is not an object: {_REDO}")
        shapes: dict[str, tuple[str, tuple[int, ...]]] = {}
        for key, entry in entries.items():
            if key == "__metadata__":
                continue
            shape = entry.get("shape") if isinstance(entry, dict) else None
            dtype = entry.get("dtype") if isinstance(entry, dict) else None
            if not (
                isinstance(dtype, str)
                and isinstance(shape, list)
                and all(_is_count(d) for d in shape)
            ):
                raise CheckpointError(
                    f"{path}: tensor {key!r} has no valid dtype and shape in its header: {_REDO}"
                )
            if any(d > MAX_DIM for d in shape):
                raise CheckpointError(
                    f"{path}: tensor {key!r} of shape {shape} has a dimension above "
                    f"MAX_DIM={MAX_DIM}; refused without reading it: {_REDO}"
                )
            shapes[key] = (dtype, tuple(shape))
        total = sum(math.prod(shape) for _, shape in shapes.values())
        if total > MAX_PARAMS:
            raise CheckpointError(
                f"{path} declares {total} numbers, above MAX_PARAMS={MAX_PARAMS}; refused "
                f"without reading it: {_REDO}"
            )
        return shapes

    def module(self, cls: type[M], device: str = "cpu") -> M:
        """The network the record describes, ``cls.from_spec(network, weights)`` on ``device``.

        Nothing is built until the record is shown to describe its weights: the spec's numbers
        and lists are capped (:data:`MAX_DIM`, :data:`MAX_LAYERS`), the weights' header is read
        (:meth:`header`), the network is built on the ``meta`` device (which allocates nothing)
        and its state dict's names, dtypes and shapes are compared with the header's. Raises
        CheckpointError naming the record if the spec is malformed (``cls.from_spec`` raises
        ValueError), too large, or does not fit the weights.
        """
        record, fix = self.path / RECORD, f"run the {self.stage} stage again"
        spec = self.network or {}
        too_large = _too_large(spec, "network")
        if too_large:
            raise CheckpointError(f"{record}: {too_large}; refused without building it; {fix}")
        header = self.header(WEIGHTS)
        try:
            with torch.device("meta"):
                shapes = cls.from_spec(spec).state_dict()
        except ValueError as err:
            raise CheckpointError(f"{record}: {err}; {fix}") from err
        implied = {
            k: (SAFETENSORS_DTYPES.get(v.dtype, str(v.dtype)), tuple(v.shape))
            for k, v in shapes.items()
        }
        if implied != header:
            raise CheckpointError(
                f"{record}: the weights do not fit the network {dict(spec)} "
                f"({_differences(implied, header)}); refused before building it; {fix}"
            )
        try:
            net = cls.from_spec(spec, self.tensors())
        except ValueError as err:
            raise CheckpointError(f"{record}: {err}; {fix}") from err
        return net.to(device)


class Buildable(Protocol):
    """A network that rebuilds from its record: ``from_spec(spec, state) -> module``."""

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any], state: Mapping[str, torch.Tensor]) -> Any: ...

    def to(self, device: str) -> Any: ...


M = TypeVar("M", bound=Buildable)


def _is_count(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def _too_large(value: Any, where: str) -> str | None:
    """Why a network spec (JSON) is too large to build even on the meta device, or None: a
    number above :data:`MAX_DIM` or a list longer than :data:`MAX_LAYERS`, anywhere in it."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int) and value > MAX_DIM:
        return f"{where}={value} is above MAX_DIM={MAX_DIM}"
    if isinstance(value, list):
        if len(value) > MAX_LAYERS:
            return f"{where} has {len(value)} entries, above MAX_LAYERS={MAX_LAYERS}"
        items: Any = enumerate(value)
    elif isinstance(value, dict):
        items = value.items()
    else:
        return None
    for key, item in items:
        found = _too_large(item, f"{where}.{key}" if isinstance(key, str) else f"{where}[{key}]")
        if found:
            return found
    return None


def _differences(
    implied: Mapping[str, tuple[str, tuple[int, ...]]],
    found: Mapping[str, tuple[str, tuple[int, ...]]],
    shown: int = 4,
) -> str:
    """The first ``shown`` tensors where the spec's network and the weights' header differ."""

    def text(entry: tuple[str, tuple[int, ...]]) -> str:
        return f"{entry[0]} {list(entry[1])}"

    lines = []
    for key in sorted({*implied, *found}):
        if key not in found:
            lines.append(f"{key}: {text(implied[key])} expected, not in the weights")
        elif key not in implied:
            lines.append(f"{key}: {text(found[key])} in the weights, not in the network")
        elif implied[key] != found[key]:
            lines.append(f"{key}: {text(found[key])}, expected {text(implied[key])}")
    more = f"; and {len(lines) - shown} more" if len(lines) > shown else ""
    return "; ".join(lines[:shown]) + more


_REDO = "run the stage again (or resume its run to rewrite the artifact)"


def state_bytes(module: torch.nn.Module) -> bytes:
    """A module's state dict as safetensors bytes (CPU, contiguous)."""
    return save_tensors({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()})


def write_artifact(
    out_dir: str | Path,
    *,
    stage: str,
    kind: str,
    files: Mapping[str, bytes],
    config: Mapping[str, Any],
    upstream: Mapping[str, Mapping[str, Any]],
    env: Mapping[str, Any] | None = None,
    network: Mapping[str, Any] | None = None,
    info: Mapping[str, Any] | None = None,
) -> Artifact:
    """Write ``files`` into ``out_dir``, then its ``artifact.json``; return the record.

    Raises ValueError / TypeError before writing anything if a field is not valid or not
    JSON-able.
    """
    if kind not in KINDS:
        raise ValueError(f"kind={kind!r}: must be one of {KINDS}")
    if RECORD in files:
        raise ValueError(f"{RECORD} is the record itself, not one of its files")
    out = Path(out_dir)
    document = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "stage": stage,
        "kind": kind,
        "network": None if network is None else dict(network),
        "env": None if env is None else dict(env),
        "config": dict(config),
        "upstream": {k: dict(v) for k, v in upstream.items()},
        "files": {name: sha256_bytes(data) for name, data in files.items()},
        "info": dict(info or {}),
    }
    text = json.dumps(document, indent=2) + "\n"  # TypeError here if a field is not JSON-able
    out.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        write_atomic(out / name, data)
    write_atomic(out / RECORD, text.encode("utf-8"))
    return _record(out, document)


def has_artifact(stage_dir: str | Path) -> bool:
    """Whether ``stage_dir`` holds a record (not whether it is valid)."""
    return (Path(stage_dir) / RECORD).is_file()


def read_artifact(
    stage_dir: str | Path,
    stage: str | tuple[str, ...] | None = None,
    kind: str | None = None,
) -> Artifact:
    """The record of ``stage_dir``, with every listed file checked against its sha256.

    ``stage`` (a name or names) and ``kind`` are what the caller expects; None accepts any.
    Raises CheckpointError naming the file and the fix: no record, invalid JSON, unknown format
    version, a field of the wrong type, another stage or kind, a missing or altered file.
    """
    run = Path(stage_dir)
    wanted = (stage,) if isinstance(stage, str) else stage
    what = " or ".join(wanted) if wanted else "stage"
    if not run.is_dir():
        raise CheckpointError(f"{run} is not a directory: pass the directory of a {what} run")
    path = run / RECORD
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: {run} holds no finished {what}; {_REDO}")
    document = read_document(path, FORMAT, FORMAT_VERSION, "artifact record", _FIELDS, _REDO)
    if wanted is not None and document["stage"] not in wanted:
        raise CheckpointError(
            f"{run} holds a {document['stage']!r} artifact, not one of stage {what}: pass the "
            f"directory of the {what} stage"
        )
    if document["kind"] not in KINDS:
        raise CheckpointError(f"{path}: kind {document['kind']!r} is not one of {KINDS}; {_REDO}")
    if kind is not None and document["kind"] != kind:
        raise CheckpointError(f"{path}: kind {document['kind']!r}, expected {kind!r}; {_REDO}")
    files = document["files"]
    if not _is_file_map(files):
        raise CheckpointError(f"{path}: 'files' must map file names to sha256 strings; {_REDO}")
    for name, identity in document["upstream"].items():
        if not _is_identity(identity):
            raise CheckpointError(
                f"{path}: upstream {name!r} is not an artifact identity (an object of 'stage', "
                f"'kind' and 'files', as Artifact.identity() writes it); {_REDO}"
            )
    artifact = _record(run, document)
    for name in files:
        artifact.read(name)
    return artifact


def _is_file_map(files: Any) -> bool:
    return isinstance(files, dict) and all(
        isinstance(k, str) and isinstance(v, str) for k, v in files.items()
    )


def _is_identity(identity: Any) -> bool:
    return (
        isinstance(identity, dict)
        and isinstance(identity.get("stage"), str)
        and isinstance(identity.get("kind"), str)
        and _is_file_map(identity.get("files"))
    )


def _record(path: Path, document: Mapping[str, Any]) -> Artifact:
    return Artifact(path=path, **{k: document[k] for k in _FIELDS})


def check_upstream(recorded: Mapping[str, Any], actual: Mapping[str, Any], what: str) -> None:
    """Raise CheckpointError unless two identities (:meth:`Artifact.identity`) are the same.

    ``what`` names the upstream in the message (e.g. ``"teacher8"``).
    """
    if dict(recorded) != dict(actual):
        keys = sorted(k for k in {*recorded, *actual} if recorded.get(k) != actual.get(k))
        lines = "\n".join(
            f"  {k}: recorded {recorded.get(k)!r}, given {actual.get(k)!r}" for k in keys
        )
        raise CheckpointError(
            f"the {what} given is not the one recorded:\n{lines}\n"
            f"pass the recorded {what}, or rebuild this stage from the given one"
        )
