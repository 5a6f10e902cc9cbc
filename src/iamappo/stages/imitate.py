"""Stage 3, policy imitation (IL): the decentralised division policy pi_f learns the central rule.

Data: run CE-MAPPO (the central rule pi_f* decides, the low-level policy pi_s acts) and store, for
every agent-step, h_i (what agent i hears, :func:`~iamappo.hierarchy.rules.division_features`) and
the central rule's one-hot instruction z_i (eq. (central control)). Training: minimise the MSE
between pi_f(h_i) and z_i over minibatches (paper: L(theta_f) = sum_t sum_i ||pi_f(h_i) - z_i||,
named an MSE loss). Reports on held-out CE-MAPPO episodes: how often the pattern pi_f's agents
choose (after confidence communication and aggregation) equals the central rule's, and how often
a teammate under that pattern is beyond delta_com.

Artifact: ``out_dir/division.safetensors`` (pi_f's weights and input statistics) and
``division.json`` (configuration, architecture, the upstream student's identity, the report).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from tqdm import tqdm

from iamappo.common.artifact import write_atomic
from iamappo.common.checkpoint import (
    CheckpointError,
    ConfigMismatchError,
    check_compatible,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from iamappo.common.config import ConfigBase, is_int
from iamappo.common.runlog import RunLog
from iamappo.env.config import FMAConfig
from iamappo.env.core import Tables, team_slots
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import Policy
from iamappo.hierarchy.rules import (
    FEATURE_SETS,
    DivisionPolicy,
    aggregate_confidence,
    central_confidence,
    division_feature_dim,
    division_features,
    pattern_from_confidence,
)
from iamappo.mappo.trainer import TrainingError

DIVISION_FILE = "division.safetensors"
DIVISION_META = "division.json"
COLUMNS = ("loss/train", "loss/heldout", "agreement/heldout", "lost/pi_f")


@dataclasses.dataclass(frozen=True)
class ImitationConfig(ConfigBase):
    """Policy imitation of the central rule (paper section III-C); defaults are what we ship."""

    episodes: int = 256
    """CE-MAPPO episodes collected for training, run as one batch of envs."""
    heldout_episodes: int = 64
    """Further CE-MAPPO episodes (seed + 1) for the held-out loss and the agreement report."""
    epochs: int = 30
    """Passes over the training pairs (h_i, z_i)."""
    batch_size: int = 4096
    """Agent-steps (h_i, z_i) per minibatch."""
    lr: float = 1e-3
    """Adam learning rate."""
    hidden_sizes: tuple[int, ...] = (64, 64)
    """Hidden widths of pi_f's MLP."""
    features: str = "o+rule"
    """pi_f's input set (:data:`~iamappo.hierarchy.rules.FEATURE_SETS`): ``"o"`` is o_i with its slot mask
    and current pattern (closest to the paper's h_i = o_i); ``"o+rule"`` adds the central rule
    applied to what agent i hears."""
    seed: int = 0
    """Seed of the training episodes (held-out: seed + 1), pi_f's init and the minibatch order."""
    device: str = "cpu"
    """Torch device of the envs and of pi_f (the low-level policy must live there too)."""
    checkpoint_every: int = 5
    """Epochs between checkpoints (the last epoch always saves)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden_sizes", tuple(self.hidden_sizes))
        need = self.need
        for name in ("episodes", "heldout_episodes", "epochs", "batch_size"):
            need(is_int(getattr(self, name)) and getattr(self, name) >= 1, name, "an int >= 1")
        for name in ("checkpoint_every", "keep_checkpoints"):
            need(is_int(getattr(self, name)) and getattr(self, name) >= 1, name, "an int >= 1")
        need(is_int(self.seed) and self.seed >= 0, "seed", "an int >= 0")
        need(self.features in FEATURE_SETS, "features", f"one of {FEATURE_SETS}")
        need(
            isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0,
            "lr",
            "a finite number > 0",
        )
        need(
            len(self.hidden_sizes) >= 1 and all(is_int(h) and h >= 1 for h in self.hidden_sizes),
            "hidden_sizes",
            "at least one layer, widths ints >= 1",
        )


@dataclasses.dataclass
class Demonstrations:
    """Agent-steps of CE-MAPPO episodes; leading axes ``[T, B, N]``."""

    h: torch.Tensor  # [T, B, N, F] pi_f's input h_i (o_i and its slot mask); [..., :4] = (p_i, v_i)
    z: torch.Tensor  # [T, B, N, K] the central rule's one-hot instruction z_i
    neighbours: torch.Tensor  # [T, B, N, N] bool, xi_i at decision time

    def digest(self) -> str:
        """sha256 of the tensors' bytes (identifies the data a checkpoint was trained on)."""
        sha = hashlib.sha256()
        for x in (self.h, self.z, self.neighbours):
            sha.update(x.detach().cpu().contiguous().numpy().tobytes())
        return sha.hexdigest()


def collect_demonstrations(
    env_config: FMAConfig,
    policy: Policy,
    episodes: int,
    seed: int,
    device: str = "cpu",
    features: str = "o+rule",
) -> Demonstrations:
    """Run ``episodes`` CE-MAPPO episodes in one batch: pi_f* decides, ``policy`` acts.

    At every step, before acting, each agent's (h_i, z_i) and the neighbour sets are stored;
    h_i is :func:`~iamappo.hierarchy.rules.division_features` of the set ``features``.
    """
    env = FMAEnv(env_config, num_envs=episodes, device=device, seed=seed)
    h, z, neighbours = [], [], []
    with torch.no_grad():
        for _ in range(env_config.episode_length):
            instruction = central_confidence(env.tables, env.state)
            h.append(division_features(env, features))
            z.append(instruction)
            neighbours.append(env.obs.neighbours)
            pattern = pattern_from_confidence(env.tables, instruction)
            env.step(policy(env, pattern), pattern)
    return Demonstrations(h=torch.stack(h), z=torch.stack(z), neighbours=torch.stack(neighbours))


def decide(
    pi_f: DivisionPolicy, tables: Tables, h: torch.Tensor, neighbours: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """(hat z ``[..., N, K]``, pattern c# ``[..., N]``) of pi_f with confidence communication."""
    with torch.no_grad():
        z_hat = pi_f(h)
    return z_hat, pattern_from_confidence(tables, aggregate_confidence(z_hat, neighbours))


def lost_teammates(
    tables: Tables, pattern: torch.Tensor, h: torch.Tensor, neighbours: torch.Tensor
) -> torch.Tensor:
    """``[..., N, S]`` bool: teammate slot under ``pattern [..., N]`` whose agent is beyond
    delta_com (``Observation.team_lost`` of that pattern), from stored h_i and neighbour sets."""
    *lead, n = pattern.shape
    kidx = tables.pattern_index(pattern).reshape(-1, n)
    pv = h[..., :4].reshape(-1, n, 4)
    _, _, lost = team_slots(tables, kidx, pv, neighbours.reshape(-1, n, n))
    return lost.view(*lead, n, -1)


def agreement_report(
    pi_f: DivisionPolicy, demos: Demonstrations, tables: Tables
) -> dict[str, float]:
    """How pi_f decides on the states of CE-MAPPO episodes, over all agent-steps.

    Keys: ``loss`` (MSE of hat z to z); ``agreement`` (fraction of agent-steps where pi_f's
    pattern after aggregation equals the central rule's) and ``agreement/F{c}`` (the same among
    agent-steps where the central rule says c); ``agreement/own`` (argmax of hat z_i alone,
    before aggregation); ``share/F{c}`` (how often it says c);
    ``lost/pi_f`` and ``lost/central`` (fraction of agent-steps with at least one teammate beyond
    delta_com under pi_f's or the central rule's pattern) and ``lost_slots/...`` (teammates
    beyond delta_com per agent-step). NaN where a pattern never occurs.
    """
    losses, chosen, alone = [], [], []
    for h, neighbours, z in zip(demos.h, demos.neighbours, demos.z, strict=True):  # over T
        z_hat, pattern = decide(pi_f, tables, h, neighbours)
        losses.append(torch.nn.functional.mse_loss(z_hat, z))
        chosen.append(pattern)
        alone.append(pattern_from_confidence(tables, z_hat))
    mine = torch.stack(chosen)
    central = pattern_from_confidence(tables, demos.z)
    agree = (mine == central).float()
    out = {
        "loss": float(torch.stack(losses).mean()),
        "agreement": float(agree.mean()),
        "agreement/own": float((torch.stack(alone) == central).float().mean()),
    }
    for c in tables.formations.tolist():
        said = central == c
        out[f"agreement/F{c}"] = float(agree[said].mean()) if bool(said.any()) else math.nan
        out[f"share/F{c}"] = float(said.float().mean())
    for name, pattern in (("pi_f", mine), ("central", central)):
        lost = lost_teammates(tables, pattern, demos.h, demos.neighbours)
        out[f"lost/{name}"] = float(lost.any(-1).float().mean())
        out[f"lost_slots/{name}"] = float(lost.sum(-1).float().mean())
    return out


def evaluate_division(
    pi_f: DivisionPolicy,
    env_config: FMAConfig,
    policy: Policy,
    episodes: int,
    seed: int,
    device: str = "cpu",
) -> dict[str, float]:
    """:func:`agreement_report` on ``episodes`` fresh seeded CE-MAPPO episodes."""
    demos = collect_demonstrations(env_config, policy, episodes, seed, device, pi_f.features)
    return agreement_report(pi_f, demos, Tables(env_config, device))


def train_imitation(
    config: ImitationConfig,
    env_config: FMAConfig,
    policy: Policy,
    out_dir: str | Path,
    upstream_meta: dict[str, Any],
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """Imitate the central rule; write ``out_dir/division.safetensors`` + ``division.json``.

    Args:
        policy: the low-level policy that acts while data is collected (in practice the
            distilled student pi_s, via ``teachers.actor_policy``); deterministic, so that a
            resumed run collects the same data.
        upstream_meta: JSON-able identity of that policy (e.g. ``artifacts.artifact_id`` of the
            student's directory), recorded in ``division.json`` and checked by
            :func:`load_division`; a top-level ``path`` entry is informational (a resumed run
            may find the student moved).
        resume: continue from the newest checkpoint in ``out_dir``.

    ``out_dir`` also holds ``checkpoints/``, ``metrics.csv`` (one row per epoch) and
    ``tensorboard/``. Returns ``out_dir``.
    """
    out = Path(out_dir)
    run_meta = {
        "stage": "imitation",
        "imitation": config.to_dict(),
        "env": env_config.to_dict(),
        "upstream": {k: v for k, v in upstream_meta.items() if k != "path"},  # path: for people
    }
    checkpoint = latest_checkpoint(out)
    if checkpoint is not None and not resume:
        raise TrainingError(f"{out} already holds a run: pass resume=True or use a new dir")
    dev = torch.device(config.device)
    tables = Tables(env_config, dev)

    # collect (h_i, z_i) under CE-MAPPO
    demos = collect_demonstrations(
        env_config, policy, config.episodes, config.seed, config.device, config.features
    )
    heldout = collect_demonstrations(
        env_config, policy, config.heldout_episodes, config.seed + 1, config.device, config.features
    )
    data_sha = hashlib.sha256((demos.digest() + heldout.digest()).encode()).hexdigest()
    h, z = demos.h.flatten(0, 2), demos.z.flatten(0, 2)  # [M, F], [M, K]

    torch.manual_seed(config.seed)
    pi_f = DivisionPolicy(
        division_feature_dim(env_config.num_agents, env_config.num_formations, config.features),
        env_config.num_formations,
        config.hidden_sizes,
        config.features,
    ).to(dev)
    pi_f.obs_norm.update(h)
    optim = torch.optim.Adam(pi_f.parameters(), lr=config.lr)
    order = torch.Generator("cpu").manual_seed(config.seed + 2)
    epoch = 0
    if checkpoint is not None:
        tree, meta, epoch = load_checkpoint(checkpoint)
        check_compatible(meta["run"], run_meta, what="imitation run")
        if meta.get("data_sha256") != data_sha:
            raise ConfigMismatchError(
                f"{checkpoint}: the demonstrations collected now differ from those it was "
                "trained on (is the low-level policy deterministic? same torch build?): "
                "start a new run directory"
            )
        pi_f.load_state_dict(tree["policy"])
        optim.load_state_dict(tree["optim"])
        order.set_state(tree["order_rng"])

    runlog = RunLog(out, COLUMNS, resume_step=epoch or None)
    bar = tqdm(total=config.epochs, initial=epoch, disable=not progress, desc="IL", unit="epoch")
    try:
        while epoch < config.epochs:
            # update: MSE of pi_f(h_i) to z_i over shuffled minibatches
            total = torch.zeros((), device=dev)
            for idx in torch.randperm(h.shape[0], generator=order).split(config.batch_size):
                idx = idx.to(dev)
                loss = torch.nn.functional.mse_loss(pi_f(h[idx]), z[idx])
                optim.zero_grad()
                loss.backward()
                optim.step()
                total += loss.detach() * idx.numel()
            train_loss = float(total) / h.shape[0]
            if not math.isfinite(train_loss):
                raise TrainingError(f"epoch {epoch + 1}: the imitation loss is {train_loss}")
            epoch += 1
            report = agreement_report(pi_f, heldout, tables)
            metrics = {
                "loss/train": train_loss,
                "loss/heldout": report["loss"],
                "agreement/heldout": report["agreement"],
                "lost/pi_f": report["lost/pi_f"],
            }
            runlog.log(epoch, metrics)
            bar.update(1)
            bar.set_postfix(loss=f"{train_loss:.4f}", agree=f"{report['agreement']:.3f}")
            if epoch % config.checkpoint_every == 0 or epoch == config.epochs:
                tree = {
                    "policy": pi_f.state_dict(),
                    "optim": optim.state_dict(),
                    "order_rng": order.get_state(),
                }
                meta = {"run": run_meta, "data_sha256": data_sha, "metrics": metrics}
                save_checkpoint(out, epoch, tree, meta, keep=config.keep_checkpoints)
    finally:
        bar.close()
        runlog.close()
    report = agreement_report(pi_f, heldout, tables)
    save_division(out, pi_f, {**run_meta, "upstream": upstream_meta, "report": report})
    return out


def save_division(out_dir: Path, pi_f: DivisionPolicy, meta: dict[str, Any]) -> None:
    """pi_f's weights (safetensors) and their description (JSON, with the weights' sha256),
    each written beside its target and renamed into place."""
    weights = save_tensors({k: v.detach().cpu().contiguous() for k, v in pi_f.state_dict().items()})
    architecture = {
        "in_dim": pi_f.in_dim,
        "num_formations": pi_f.num_formations,
        "hidden_sizes": list(pi_f.hidden),
        "features": pi_f.features,
    }
    document = {
        **meta,
        "architecture": architecture,
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
    }
    text = (
        json.dumps(document, indent=2) + "\n"
    )  # TypeError before writing if meta is not JSON-able
    out_dir.mkdir(parents=True, exist_ok=True)
    write_atomic(out_dir / DIVISION_FILE, weights)
    write_atomic(out_dir / DIVISION_META, text.encode("utf-8"))


def division_identity(meta: dict[str, Any]) -> dict[str, Any]:
    """What a downstream stage records of a pi_f artifact: its stage and the sha256 of its
    weights (``meta`` as :func:`load_division` returns it, which checked that sha256)."""
    return {"stage": "imitation", "weights_sha256": meta["weights_sha256"]}


def load_division(
    run_dir: str | Path,
    expected_upstream: dict[str, Any] | None = None,
    device: str = "cpu",
) -> tuple[DivisionPolicy, dict[str, Any]]:
    """(pi_f, its JSON description) from an imitation directory; never executes code.

    With ``expected_upstream`` (the ``upstream_meta`` of the student in use), refuses a pi_f that
    was imitated under another low-level policy; a top-level ``path`` entry is informational and
    not compared, so run directories can move. Raises CheckpointError naming the
    file, the problem and the fix.
    """
    run = Path(run_dir)
    json_path, weights_path = run / DIVISION_META, run / DIVISION_FILE
    try:
        meta = json.loads(json_path.read_text())
        data = weights_path.read_bytes()
        weights = load_tensors(data)
    except Exception as err:  # missing files, bad JSON, or a file safetensors refuses
        raise CheckpointError(
            f"{run}: no readable {DIVISION_FILE} + {DIVISION_META} ({err}); run the imitation "
            "stage (train_imitation) first"
        ) from err
    digest = hashlib.sha256(data).hexdigest()
    if meta.get("weights_sha256") != digest:
        raise CheckpointError(
            f"{weights_path}: sha256 {digest} is not the {meta.get('weights_sha256')} recorded "
            f"in {json_path}; the pair was not written together: re-run the imitation stage"
        )
    if expected_upstream is not None:
        recorded = meta.get("upstream")
        recorded = recorded if isinstance(recorded, dict) else {}
        expected = json.loads(json.dumps(expected_upstream))
        keys = sorted(
            k for k in {*recorded, *expected} if k != "path" and recorded.get(k) != expected.get(k)
        )
        if keys:
            raise CheckpointError(
                f"{json_path}: pi_f was imitated under another low-level policy (upstream "
                f"differs in {keys}): re-run train_imitation with the current student, or use "
                "the student it records"
            )
    arch = meta.get("architecture", {})
    if arch.get("features") not in FEATURE_SETS:
        raise CheckpointError(
            f"{json_path}: its architecture records no input feature set of {FEATURE_SETS} "
            f"(got {arch.get('features')!r}; made by an older iamappo?): re-run the imitation stage"
        )
    try:
        pi_f = DivisionPolicy(
            arch["in_dim"], arch["num_formations"], arch["hidden_sizes"], arch["features"]
        )
        pi_f.load_state_dict(weights)
    except (KeyError, TypeError, ValueError, RuntimeError) as err:
        raise CheckpointError(
            f"{json_path}: its architecture does not match {DIVISION_FILE} ({err}): re-run "
            "the imitation stage"
        ) from err
    return pi_f.to(device), meta
