"""A stage's trained actor on disk: the one format every stage writes and reads.

Layout, in the stage's run directory::

    run_dir/
        policy.safetensors   the actor's state dict (weights, log std, input statistics)
        policy.json          format, version, stage, network, sha256 of policy.safetensors,
                             and the stage's own description (env config, stage config, upstream)

``policy.json`` holds what rebuilds the network (``network``: obs_dim, act_dim, hidden_sizes) and
the ``meta`` the stage passed to :func:`save_actor`. The std's initial value is not needed: the
learned ``log_std`` is a saved parameter. Loading uses ``json`` and ``safetensors`` only, so an
artifact from an untrusted source can be refused but never runs code.

Each file is written beside its final name and moved there with ``os.replace``: the weights
first, then the JSON. A crash between the two leaves a JSON whose sha256 does not match the new
weights, which :func:`load_actor` refuses, so a torn pair is never loaded as a policy.

Downstream stages record :func:`artifact_id` of each artifact they are built from and compare it
with :func:`check_upstream` when they are loaded or resumed.
"""

from __future__ import annotations

import hashlib
import json
import os
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from torch import nn

from iamappo.common.checkpoint import CheckpointError, read_document
from iamappo.common.networks import GaussianActor

FORMAT = "iamappo-policy"
FORMAT_VERSION = 1
POLICY_FILE = "policy.safetensors"
POLICY_META = "policy.json"

_RESERVED = ("format", "version", "network", "weights_sha256")
_TRAIN_FIRST = "train the stage first (or resume its run to rewrite the artifact)"


def actor_spec(actor: GaussianActor) -> dict[str, Any]:
    """What rebuilds ``actor``'s network: ``{"obs_dim", "act_dim", "hidden_sizes"}``."""
    linears = [m for m in actor.mean.net if isinstance(m, nn.Linear)]
    return {
        "obs_dim": linears[0].in_features,
        "act_dim": linears[-1].out_features,
        "hidden_sizes": [m.out_features for m in linears[:-1]],
    }


def save_actor(out_dir: str | Path, actor: GaussianActor, meta: Mapping[str, Any]) -> Path:
    """Write ``out_dir/policy.safetensors`` and ``out_dir/policy.json``; return ``out_dir``.

    ``meta`` is the stage's JSON-able description and must hold ``stage`` (str, e.g.
    ``"teacher"``) and ``env`` (the FMAConfig dict); by convention also the stage's config and
    the :func:`artifact_id` of its upstream artifacts. The keys format, version, network and
    weights_sha256 are this module's. Raises ValueError / TypeError before writing anything if
    ``meta`` is not valid.
    """
    if not isinstance(meta.get("stage"), str) or not isinstance(meta.get("env"), Mapping):
        raise ValueError("meta must hold 'stage' (str) and 'env' (the FMAConfig dict)")
    clash = sorted(set(_RESERVED) & set(meta))
    if clash:
        raise ValueError(f"meta keys {clash} are reserved for {POLICY_META}'s own fields")
    out = Path(out_dir)
    weights = save_tensors(
        {k: v.detach().to("cpu").contiguous() for k, v in actor.state_dict().items()}
    )
    document = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "stage": meta["stage"],
        "network": actor_spec(actor),
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
        **{k: v for k, v in meta.items() if k != "stage"},
    }
    text = json.dumps(document, indent=2) + "\n"  # TypeError here if meta is not JSON-able
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / POLICY_FILE, weights)
    write_atomic(out / POLICY_META, text.encode("utf-8"))
    return out


def load_actor(
    run_dir: str | Path, stage: str | tuple[str, ...] | None = None, device: str = "cpu"
) -> tuple[GaussianActor, dict[str, Any]]:
    """(actor on ``device``, the ``meta`` given to :func:`save_actor`) from a run directory.

    ``stage`` (a name or a tuple of names) is the stage the caller expects; None accepts any.
    Raises CheckpointError, naming the file and the fix, if a file is missing or corrupt (its
    sha256 differs from the recorded one, or it is not safetensors / JSON), if the artifact is
    of another stage, or if the weights do not fit the recorded network.
    """
    run = Path(run_dir)
    document = _read_document(run, stage)
    weights_path = run / POLICY_FILE
    weights = _read_weights(weights_path, document["weights_sha256"])
    try:
        tensors = load_tensors(weights)
    except SafetensorError as err:
        raise CheckpointError(
            f"{weights_path} is not readable as safetensors ({err}): {_TRAIN_FIRST}"
        ) from err
    net = document["network"]
    actor = GaussianActor(net["obs_dim"], net["act_dim"], net["hidden_sizes"], init_log_std=0.0)
    try:
        actor.load_state_dict(tensors)
    except RuntimeError as err:
        raise CheckpointError(
            f"{weights_path} does not fit the network {net} described in {POLICY_META} ({err}): "
            f"the two files come from different runs; {_TRAIN_FIRST}"
        ) from err
    meta = {"stage": document["stage"]}
    meta |= {k: v for k, v in document.items() if k not in (*_RESERVED, "stage")}
    return actor.to(device), meta


def artifact_id(run_dir: str | Path) -> dict[str, Any]:
    """``{"stage", "weights_sha256", "path"}`` of an artifact, for a downstream stage to record.

    The identity is the stage and the sha256 of the weights (checked against the file, so a
    corrupt artifact has no identity); ``path`` (absolute) is recorded for people and is not part
    of it, so a run directory can be moved. Raises CheckpointError as :func:`load_actor`.
    """
    run = Path(run_dir)
    document = _read_document(run, None)
    _read_weights(run / POLICY_FILE, document["weights_sha256"])
    return {
        "stage": document["stage"],
        "weights_sha256": document["weights_sha256"],
        "path": str(run.resolve()),
    }


def check_upstream(recorded: Mapping[str, Any], actual: Mapping[str, Any], what: str) -> None:
    """Raise CheckpointError unless two :func:`artifact_id` s name the same artifact.

    ``what`` names the upstream in the message (e.g. ``"teacher F4"``). ``path`` is ignored.
    """
    keys = [k for k in dict.fromkeys([*recorded, *actual]) if k != "path"]
    diffs = [k for k in keys if recorded.get(k) != actual.get(k)]
    if diffs:
        lines = "\n".join(
            f"  {k}: recorded {recorded.get(k)!r}, given {actual.get(k)!r}" for k in diffs
        )
        raise CheckpointError(
            f"the {what} given ({actual.get('path')}) is not the one recorded "
            f"({recorded.get('path')}):\n{lines}\n"
            f"pass the recorded {what}, or rebuild this stage from the given one"
        )


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to a unique sibling, fsync it, rename it onto ``path``, fsync the dir."""
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    finally:
        tmp.unlink(missing_ok=True)


def _read_document(run: Path, stage: str | tuple[str, ...] | None) -> dict[str, Any]:
    """policy.json, checked: format, version, fields, and the expected stage."""
    path = run / POLICY_META
    wanted = (stage,) if isinstance(stage, str) else stage
    what = " or ".join(wanted) if wanted else "stage"
    if not run.is_dir():
        raise CheckpointError(
            f"{run} is not a directory: pass the run directory of a trained {what}"
        )
    if not path.is_file():
        raise CheckpointError(f"{path} is missing: {run} holds no trained {what}; {_TRAIN_FIRST}")
    fields = {"stage": str, "weights_sha256": str, "network": dict}
    document = read_document(path, FORMAT, FORMAT_VERSION, "policy artifact", fields, _TRAIN_FIRST)
    if not _valid_network(document["network"]):
        raise CheckpointError(
            f"{path}: network {document['network']} is malformed (expected positive ints obs_dim, "
            f"act_dim and a list hidden_sizes): {_TRAIN_FIRST}"
        )
    if wanted is not None and document["stage"] not in wanted:
        raise CheckpointError(
            f"{run} holds a {document['stage']!r} artifact, not a {what}: pass the run directory "
            f"of the {what} stage"
        )
    return document


def _valid_network(net: dict[str, Any]) -> bool:
    def positive(x: Any) -> bool:
        return isinstance(x, int) and not isinstance(x, bool) and x >= 1

    hidden = net.get("hidden_sizes")
    return (
        positive(net.get("obs_dim"))
        and positive(net.get("act_dim"))
        and isinstance(hidden, list)
        and all(positive(h) for h in hidden)
    )


def _read_weights(path: Path, recorded: str) -> bytes:
    if not path.is_file():
        raise CheckpointError(f"{path} is missing, so the artifact is incomplete: {_TRAIN_FIRST}")
    weights = path.read_bytes()
    actual = hashlib.sha256(weights).hexdigest()
    if actual != recorded:
        raise CheckpointError(
            f"{path} is corrupt or from another run: its sha256 {actual} is not the {recorded} "
            f"recorded in {POLICY_META}; {_TRAIN_FIRST}"
        )
    return weights
