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
"""

from __future__ import annotations

import dataclasses
import json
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

    def module(self, cls: type[M], device: str = "cpu") -> M:
        """The network the record describes, ``cls.from_spec(network, weights)`` on ``device``.

        Raises CheckpointError naming the record if the network spec is malformed or the
        weights do not fit it (``cls.from_spec`` raises ValueError for both).
        """
        try:
            net = cls.from_spec(self.network or {}, self.tensors())
        except ValueError as err:
            raise CheckpointError(
                f"{self.path / RECORD}: {err}; run the {self.stage} stage again"
            ) from err
        return net.to(device)


class Buildable(Protocol):
    """A network that rebuilds from its record: ``from_spec(spec, state) -> module``."""

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any], state: Mapping[str, torch.Tensor]) -> Any: ...

    def to(self, device: str) -> Any: ...


M = TypeVar("M", bound=Buildable)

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
    if kind is not None and document["kind"] != kind:
        raise CheckpointError(f"{path}: kind {document['kind']!r}, expected {kind!r}; {_REDO}")
    files = document["files"]
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise CheckpointError(f"{path}: 'files' must map file names to sha256 strings; {_REDO}")
    artifact = _record(run, document)
    for name in files:
        artifact.read(name)
    return artifact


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
