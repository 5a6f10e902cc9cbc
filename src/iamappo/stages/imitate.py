"""Stage ``imitate``, policy imitation (IL): the decentralised pi_f learns the central rule.

Data: run CE-MAPPO (the central rule pi_f* decides, the distilled pi_s acts) and store, for
every agent-step, h_i (what agent i hears, :func:`~iamappo.hierarchy.rules.division_features`) and
the central rule's one-hot instruction z_i (eq. (central control)). Training: minimise the MSE
between pi_f(h_i) and z_i over minibatches (paper: L(theta_f) = sum_t sum_i ||pi_f(h_i) - z_i||,
named an MSE loss). With ``dagger_rounds``, rounds of pi_f's own closed loop, labelled by the
central rule, join the data (DAgger). Reports on held-out CE-MAPPO episodes: how often the
pattern pi_f's agents choose (after confidence communication and aggregation) equals the central
rule's, and how often a teammate under that pattern is beyond delta_com; and the same in pi_f's
own closed loop.

``train`` writes, into its directory (``imitate`` in a reproduce run)::

    artifact.json         the record (stage "imitate", kind "division_policy"; config =
                          ImitateConfig, upstream = "distill", info = the agreement report)
    weights.safetensors   pi_f's state dict (weights and input statistics)
    checkpoints/          the resumable run's checkpoints (per ``checkpoint_every`` epochs)
    metrics.csv           train and held-out loss, agreement, one row per epoch
    tensorboard/          the same
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import torch

from iamappo.common.artifact import (
    WEIGHTS,
    Artifact,
    check_upstream,
    read_artifact,
    state_bytes,
    write_artifact,
)
from iamappo.common.config import ConfigBase
from iamappo.common.errors import TrainingError
from iamappo.common.files import tensor_digest
from iamappo.common.networks import INPUTS
from iamappo.common.run import Run, restore, snapshot
from iamappo.env.config import FMAConfig
from iamappo.env.core import OWN_PV, SLOT_DIM, Tables, team_slots
from iamappo.env.fma import FMAEnv
from iamappo.hierarchy.rollout import Policy, actor_policy
from iamappo.hierarchy.rules import (
    FEATURE_SETS,
    DivisionPolicy,
    aggregate_confidence,
    central_confidence,
    division_feature_dim,
    division_features,
    local_confidence,
    pattern_from_confidence,
)
from iamappo.stages import distill

STAGE = "imitate"
COLUMNS = ("loss/train", "loss/heldout", "agreement/heldout", "lost/pi_f")


@dataclasses.dataclass(frozen=True)
class ImitateConfig(ConfigBase):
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
    features: str = "o"
    """pi_f's input set (:data:`~iamappo.hierarchy.rules.FEATURE_SETS`): ``"o"`` is o_i with its
    slot mask and current pattern (the paper's h_i = o_i); ``"o+rule"``, a labelled variant,
    adds the central rule applied to what agent i hears."""
    inputs: str = "raw"
    """What pi_f computes on (``common.networks.INPUTS``): h_i as it is, or with its o_i part
    relative to p_i (see docs/assumptions.md)."""
    dagger_rounds: int = 0
    """Rounds of pi_f's own closed loop (DAgger): at evenly spaced epochs, ``dagger_episodes``
    episodes in which pi_f decides (with confidence communication) and pi_s acts, every
    agent-step labelled with the central rule's instruction there; the pairs join the training
    set. 0 is the paper's imitation, on CE-MAPPO's states alone."""
    dagger_episodes: int = 64
    """Episodes per DAgger round."""
    seed: int = 0
    """Seed of the training episodes (held-out: seed + 1), pi_f's init and the minibatch order."""
    device: str = "cpu"
    """Torch device of the envs, of pi_s and of pi_f."""
    checkpoint_every: int = 5
    """Epochs between checkpoints (the last epoch always saves)."""
    keep_checkpoints: int = 3
    """Checkpoints kept on disk."""

    def validate(self) -> None:
        need = self.need
        for name in ("episodes", "heldout_episodes", "epochs", "batch_size"):
            need(getattr(self, name) >= 1, name, "an int >= 1")
        for name in ("checkpoint_every", "keep_checkpoints", "dagger_episodes"):
            need(getattr(self, name) >= 1, name, "an int >= 1")
        need(
            0 <= self.dagger_rounds < self.epochs,
            "dagger_rounds",
            f"an int from 0 to epochs - 1 = {self.epochs - 1} (each round starts an epoch)",
        )
        self.need_seed()
        need(self.features in FEATURE_SETS, "features", f"one of {FEATURE_SETS}")
        need(self.inputs in INPUTS, "inputs", f"one of {list(INPUTS)}")
        need(math.isfinite(self.lr) and self.lr > 0, "lr", "a finite number > 0")
        need(
            len(self.hidden_sizes) >= 1 and all(h >= 1 for h in self.hidden_sizes),
            "hidden_sizes",
            "at least one layer, widths ints >= 1",
        )


@dataclasses.dataclass
class Demonstrations:
    """Agent-steps of CE-MAPPO episodes; leading axes ``[T, B, N]``."""

    h: torch.Tensor  # [T, B, N, F] pi_f's input h_i (o_i, ...); [..., OWN_PV] = (p_i, v_i)
    z: torch.Tensor  # [T, B, N, K] the central rule's one-hot instruction z_i
    neighbours: torch.Tensor  # [T, B, N, N] bool, xi_i at decision time


def collect_demonstrations(
    env_config: FMAConfig,
    policy: Policy,
    episodes: int,
    seed: int,
    device: str = "cpu",
    features: str = "o",
    pi_f: DivisionPolicy | None = None,
) -> Demonstrations:
    """Run ``episodes`` episodes in one batch: pi_f* decides (CE-MAPPO), or ``pi_f`` with
    confidence communication if given (its own closed loop, DAgger); ``policy`` acts.

    At every step, before acting, each agent's (h_i, z_i) and the neighbour sets are stored;
    h_i is :func:`~iamappo.hierarchy.rules.division_features` of the set ``features``, z_i the
    central rule's instruction on that state, whoever decides.
    """
    env = FMAEnv(env_config, num_envs=episodes, device=device, seed=seed)
    h, z, neighbours = [], [], []
    with torch.no_grad():
        for _ in range(env_config.episode_length):
            instruction = central_confidence(env.tables, env.state)
            h.append(division_features(env, features))
            z.append(instruction)
            neighbours.append(env.obs.neighbours)
            if pi_f is None:
                pattern = pattern_from_confidence(env.tables, instruction)
            else:
                pattern = decide(pi_f, env.tables, h[-1], neighbours[-1])[1]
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
    pv = h[..., OWN_PV].reshape(-1, n, SLOT_DIM)
    _, _, lost = team_slots(tables, kidx, pv, neighbours.reshape(-1, n, n))
    return lost.view(*lead, n, -1)


def agreement_report(
    pi_f: DivisionPolicy, demos: Demonstrations, tables: Tables
) -> dict[str, float]:
    """How pi_f decides on the states of CE-MAPPO episodes, over all agent-steps.

    Keys: ``loss`` (MSE of hat z to z); ``agreement`` (fraction of agent-steps where pi_f's
    pattern after aggregation equals the central rule's) and ``agreement/F{c}`` (the same among
    agent-steps where the central rule says c); ``agreement/own`` (argmax of hat z_i alone,
    before aggregation); ``agreement/local`` and ``agreement/local/F{c}`` (the same for the
    no-network baseline :class:`~iamappo.hierarchy.rules.LocalRule`, the central rule at each
    agent's own estimate of beta with the same communication: what pi_f's imitation is measured
    against); ``share/F{c}`` (how often it says c);
    ``lost/pi_f`` and ``lost/central`` (fraction of agent-steps with at least one teammate beyond
    delta_com under pi_f's or the central rule's pattern) and ``lost_slots/...`` (teammates
    beyond delta_com per agent-step). NaN where a pattern never occurs.
    """
    losses, chosen, alone, local = [], [], [], []
    for h, neighbours, z in zip(demos.h, demos.neighbours, demos.z, strict=True):  # over T
        z_hat, pattern = decide(pi_f, tables, h, neighbours)
        losses.append(torch.nn.functional.mse_loss(z_hat, z))
        chosen.append(pattern)
        alone.append(pattern_from_confidence(tables, z_hat))
        phi_local = aggregate_confidence(local_confidence(tables, h), neighbours)
        local.append(pattern_from_confidence(tables, phi_local))
    mine = torch.stack(chosen)
    central = pattern_from_confidence(tables, demos.z)
    agree = (mine == central).float()
    agree_local = (torch.stack(local) == central).float()
    out = {
        "loss": float(torch.stack(losses).mean()),
        "agreement": float(agree.mean()),
        "agreement/own": float((torch.stack(alone) == central).float().mean()),
        "agreement/local": float(agree_local.mean()),
    }
    for c in tables.formations.tolist():
        said = central == c
        out[f"agreement/F{c}"] = float(agree[said].mean()) if bool(said.any()) else math.nan
        out[f"agreement/local/F{c}"] = (
            float(agree_local[said].mean()) if bool(said.any()) else math.nan
        )
        out[f"share/F{c}"] = float(said.float().mean())
    for name, pattern in (("pi_f", mine), ("central", central)):
        lost = lost_teammates(tables, pattern, demos.h, demos.neighbours)
        out[f"lost/{name}"] = float(lost.any(-1).float().mean())
        out[f"lost_slots/{name}"] = float(lost.sum(-1).float().mean())
    return out


def train(
    config: ImitateConfig,
    distill_dir: str | Path,
    out_dir: str | Path,
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """Imitate the central rule under the distilled pi_s of ``distill_dir``; write pi_f's
    artifact (``artifact.json`` + ``weights.safetensors``).

    pi_s acts (its mean action, deterministic, so that a resumed run collects the same data)
    while the central rule decides, in the env pi_s was distilled in. ``out_dir`` also holds
    ``checkpoints/``, ``metrics.csv`` (one row per epoch) and ``tensorboard/``. A directory that
    holds a run is refused unless ``resume`` (TrainingError); resuming continues from the newest
    checkpoint, and is refused (ConfigMismatchError) under another configuration, another pi_s
    or if the demonstrations collected now differ (sha256) from those it was trained on.
    Returns ``out_dir``.
    """
    out = Path(out_dir)
    Run.check_start(out, resume)  # before collecting: a refusal costs nothing
    student, student_record = distill.load(distill_dir, device=config.device)
    env_config = FMAConfig.from_dict(student_record.env or {})
    policy = actor_policy(student)
    dev = torch.device(config.device)
    tables = Tables(env_config, dev)

    # collect (h_i, z_i) under CE-MAPPO
    demos = collect_demonstrations(
        env_config, policy, config.episodes, config.seed, config.device, config.features
    )
    heldout = collect_demonstrations(
        env_config, policy, config.heldout_episodes, config.seed + 1, config.device, config.features
    )
    run_meta = {
        "stage": STAGE,
        "config": config,
        "env": env_config,
        "upstream": {"distill": student_record.identity()},
        "data_sha256": tensor_digest(
            demos.h, demos.z, demos.neighbours, heldout.h, heldout.z, heldout.neighbours
        ),
    }
    h, z = demos.h.flatten(0, 2), demos.z.flatten(0, 2)  # [M, F], [M, K]

    torch.manual_seed(config.seed)
    pi_f = DivisionPolicy(
        division_feature_dim(env_config.num_agents, env_config.num_formations, config.features),
        env_config.num_formations,
        config.hidden_sizes,
        config.features,
        config.inputs,
    ).to(dev)
    pi_f.obs_norm.update(pi_f.features_of(h))
    optim = torch.optim.Adam(pi_f.parameters(), lr=config.lr)
    order = torch.Generator("cpu").manual_seed(config.seed + 2)
    run = Run(
        out,
        run_meta,
        COLUMNS,
        config.epochs,
        resume=resume,
        progress=progress,
        desc="IL",
        unit="epoch",
        checkpoint_every=config.checkpoint_every,
        keep_checkpoints=config.keep_checkpoints,
    )
    parts: dict[str, Any] = {"policy": pi_f, "optim": optim, "order_rng": order}
    own = distill.StudentPairs(h.shape[-1], dev, act_dim=env_config.num_formations)
    if config.dagger_rounds:
        parts["dagger"] = own
    if run.restored is not None:
        restore(run.restored, parts)
    starts = distill.dagger_starts(config.epochs, config.dagger_rounds)

    with run:
        while not run.finished:
            if own.rounds < config.dagger_rounds and run.step >= starts[own.rounds]:
                seed = config.seed + 1000 * (own.rounds + 1)  # never a collection seed above
                closed = collect_demonstrations(
                    env_config,
                    policy,
                    config.dagger_episodes,
                    seed,
                    config.device,
                    config.features,
                    pi_f,
                )
                own.add(closed.h.flatten(0, 2), closed.z.flatten(0, 2))
            data_h, data_z = (
                (torch.cat([h, own.obs]), torch.cat([z, own.action])) if own.rounds else (h, z)
            )
            # update: MSE of pi_f(h_i) to z_i over shuffled minibatches
            total = torch.zeros((), device=dev)
            for idx in torch.randperm(data_h.shape[0], generator=order).split(config.batch_size):
                idx = idx.to(dev)
                h_batch, z_batch = data_h.index_select(0, idx), data_z.index_select(0, idx)
                loss = torch.nn.functional.mse_loss(pi_f(h_batch), z_batch)
                optim.zero_grad()
                loss.backward()
                optim.step()
                total += loss.detach() * idx.numel()
            train_loss = float(total) / data_h.shape[0]
            if not math.isfinite(train_loss):
                raise TrainingError(f"epoch {run.step + 1}: the imitation loss is {train_loss}")
            report = agreement_report(pi_f, heldout, tables)
            metrics = {
                "loss/train": train_loss,
                "loss/heldout": report["loss"],
                "agreement/heldout": report["agreement"],
                "lost/pi_f": report["lost/pi_f"],
            }
            postfix = {"loss": f"{train_loss:.4f}", "agree": f"{report['agreement']:.3f}"}
            run.advance(metrics, state=lambda: snapshot(parts), postfix=postfix)
    write_artifact(
        out,
        stage=STAGE,
        kind="division_policy",
        files={WEIGHTS: state_bytes(pi_f)},
        config=config.to_dict(),
        upstream={"distill": student_record.identity()},
        env=env_config.to_dict(),
        network=pi_f.spec(),
        info=agreement_report(pi_f, heldout, tables)
        | closed_loop_report(
            pi_f, env_config, policy, config.heldout_episodes, config.seed + 1, config.device
        ),
    )
    return out


def closed_loop_report(
    pi_f: DivisionPolicy,
    env_config: FMAConfig,
    policy: Policy,
    episodes: int,
    seed: int,
    device: str = "cpu",
) -> dict[str, float]:
    """:func:`agreement_report` keyed ``closed/...``, on ``episodes`` episodes of ``seed`` in
    which ``pi_f`` decides and ``policy`` acts: how pi_f agrees with the central rule on the
    states it leads to itself, not on CE-MAPPO's."""
    closed = collect_demonstrations(env_config, policy, episodes, seed, device, pi_f.features, pi_f)
    report = agreement_report(pi_f, closed, Tables(env_config, device))
    return {f"closed/{k}": v for k, v in report.items()}


def load(
    run_dir: str | Path, distill_dir: str | Path | None = None, device: str = "cpu"
) -> tuple[DivisionPolicy, Artifact]:
    """(pi_f on ``device``, its record) from an imitate run directory; never executes code.

    ``record.config`` is the ImitateConfig dict, ``record.info`` the agreement report. With
    ``distill_dir``, refuses a pi_f that was imitated under another pi_s than that one (the
    identity compares files by sha256, not paths, so run directories can move). Raises
    CheckpointError naming the file, the problem and the fix.
    """
    artifact = read_artifact(run_dir, stage=STAGE, kind="division_policy")
    pi_f = artifact.module(DivisionPolicy, device)
    if distill_dir is not None:
        actual = read_artifact(distill_dir, stage=distill.STAGE, kind="actor").identity()
        check_upstream(
            artifact.upstream.get("distill", {}),
            actual,
            what=f"distill run (the low-level policy pi_s {run_dir} was imitated under)",
        )
    return pi_f, artifact


def evaluate(
    run_dir: str | Path,
    distill_dir: str | Path,
    episodes: int = 600,
    seed: int = 12345,
    device: str = "cpu",
) -> dict[str, float]:
    """:func:`agreement_report` of pi_f on ``episodes`` fresh CE-MAPPO episodes (seed ``seed``)
    in which the pi_s of ``distill_dir`` (the one pi_f was imitated under) acts, and
    :func:`closed_loop_report` on the same seed."""
    pi_f, _ = load(run_dir, distill_dir, device)
    student, student_record = distill.load(distill_dir, device=device)
    env_config = FMAConfig.from_dict(student_record.env or {})
    policy = actor_policy(student)
    demos = collect_demonstrations(env_config, policy, episodes, seed, device, pi_f.features)
    return agreement_report(pi_f, demos, Tables(env_config, device)) | closed_loop_report(
        pi_f, env_config, policy, episodes, seed, device
    )
