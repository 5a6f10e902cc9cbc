"""Stage imitate, policy imitation: data, reports on hand-built data, training, artifact, resume."""

import json
import math
import shutil
from pathlib import Path

import pytest
import torch

import iamappo.common.run
from iamappo.common.artifact import RECORD, WEIGHTS, read_artifact, state_bytes, write_artifact
from iamappo.common.checkpoint import latest_checkpoint, load_checkpoint
from iamappo.common.errors import CheckpointError, ConfigError, TrainingError
from iamappo.common.networks import GaussianActor
from iamappo.common.runlog import read_csv
from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.core import Tables
from iamappo.hierarchy.rollout import actor_policy, heuristic_policy, random_policy
from iamappo.hierarchy.rules import (
    DivisionPolicy,
    LearnedRule,
    central_confidence,
    division_feature_dim,
    division_features,
)
from iamappo.stages import distill, imitate
from iamappo.stages.distill import DistillConfig
from iamappo.stages.imitate import (
    Demonstrations,
    ImitateConfig,
    agreement_report,
    collect_demonstrations,
    lost_teammates,
)

# short episodes with the pursuer 1-6 m away: both patterns occur, little chatter
EASY = FMAConfig(episode_length=10, adversary_init_distance=(1.0, 6.0))


def make_student(out: Path, env: FMAConfig, seed: int = 0) -> Path:
    """A distill artifact: pi_s an untrained GaussianActor (near-zero mean actions)."""
    torch.manual_seed(seed)
    actor = GaussianActor(env.team_obs_dim, 2, (16,), init_log_std=-0.5)
    write_artifact(
        out,
        stage="distill",
        kind="actor",
        files={WEIGHTS: state_bytes(actor)},
        config=DistillConfig().to_dict(),
        upstream={},
        env=env.to_dict(),
        network=actor.spec(),
    )
    return out


class Constant(DivisionPolicy):
    """pi_f stand-in: the same confidence ``[K]`` for every agent."""

    def __init__(self, z: list[float]) -> None:
        super().__init__(division_feature_dim(8, 2), len(z), (4,))
        self.z = torch.tensor(z)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return self.z.expand(*h.shape[:-1], len(self.z))


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def easy_student(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_student(tmp_path_factory.mktemp("distill"), EASY)


@pytest.fixture(scope="module")
def easy_run(tmp_path_factory: pytest.TempPathFactory, easy_student: Path) -> Path:
    config = ImitateConfig(
        episodes=128, heldout_episodes=64, epochs=30, batch_size=256, lr=3e-3, seed=0
    )
    out = tmp_path_factory.mktemp("imitate")
    return imitate.train(config, easy_student, out, progress=False)


def test_demonstrations_hold_the_central_rules_instructions() -> None:
    demos = collect_demonstrations(EASY, heuristic_policy, episodes=4, seed=2)
    assert demos.h.shape == (
        10,
        4,
        8,
        43,
    )  # o_i, its slot mask, the pattern (features 'o') and demos.z.shape == (10, 4, 8, 2)
    assert bool((demos.z.sum(-1) == 1).all())  # one-hot
    # the first step is the reset state under seed 2
    env = FMAEnv(EASY, num_envs=4, seed=2)
    torch.testing.assert_close(demos.h[0], division_features(env))
    assert torch.equal(demos.neighbours[0], env.obs.neighbours)


def test_lost_teammates_equal_the_envs_team_lost() -> None:
    env = FMAEnv(FMAConfig(), num_envs=16, seed=4)
    for _ in range(30):
        pattern = torch.where(torch.rand(16, 8, generator=env.generator) < 0.5, 8, 4)
        env.step(random_policy(env, pattern), pattern)
        h = division_features(env)
        lost = lost_teammates(env.tables, env.state.pattern, h, env.obs.neighbours)
        assert torch.equal(lost, env.obs.team_lost)


def test_agreement_report_on_hand_built_demonstrations() -> None:
    tables = Tables(FMAConfig())
    # one step, one env: agents 0-3 in a 0.3 m square (they hear each other), 4-7 far apart
    p = torch.tensor([[0, 0], [0.3, 0], [0, 0.3], [0.3, 0.3], [5, 0], [9, 0], [13, 0], [17, 0.0]])
    h = torch.zeros(1, 1, 8, division_feature_dim(8, 2))
    h[..., :2] = p
    neighbours = torch.cdist(p, p) < 2.0
    neighbours.fill_diagonal_(False)
    z = torch.zeros(1, 1, 8, 2)
    z[..., :6, 0] = 1.0  # the central rule says F8 to agents 0-5 and F4 to 6-7
    z[..., 6:, 1] = 1.0
    demos = Demonstrations(h=h, z=z, neighbours=neighbours[None, None])
    report = agreement_report(Constant([1.0, 0.0]), demos, tables)  # pi_f: always F8
    assert report["agreement"] == report["agreement/own"] == 6 / 8
    # Local from h_i alone: no slot is marked heard and the pursuer sits at the origin, so each
    # agent's own position is its centre; 0-3 (beta <= 0.43 m) say F4, 4-7 (>= 5 m) say F8, and
    # the aggregation over 0-3 keeps F4: right for agents 4 and 5 only
    assert report["agreement/local"] == 2 / 8
    assert report["agreement/local/F8"] == pytest.approx(2 / 6)
    assert report["agreement/local/F4"] == 0.0
    assert report["agreement/F8"] == 1.0 and report["agreement/F4"] == 0.0
    assert report["share/F8"] == 6 / 8 and report["share/F4"] == 2 / 8
    assert report["loss"] == pytest.approx(2 * 2 / 16)  # two agents off by 1 in both entries
    # under F8 every agent misses some teammate; under the central rule's pattern agents 0-3
    # (F8) miss 4-7 and 6-7 (F4) miss their group {4..7} entirely
    assert report["lost/pi_f"] == 1.0 and report["lost_slots/pi_f"] == (4 * 4 + 4 * 7) / 8
    assert report["lost/central"] == 1.0
    assert report["lost_slots/central"] == (4 * 4 + 2 * 7 + 2 * 3) / 8


def test_imitation_learns_the_central_rule_on_an_easy_dataset(easy_run: Path) -> None:
    rows = read_csv(easy_run / "metrics.csv")
    assert rows["step"] == [float(e) for e in range(1, 31)]
    assert rows["loss/train"][-1] < 0.25 * rows["loss/train"][0]
    assert rows["loss/heldout"][-1] < 0.5 * rows["loss/heldout"][0]
    report = read_artifact(easy_run, stage="imitate", kind="division_policy").info
    majority = max(report["share/F8"], report["share/F4"])
    assert 0.2 < report["share/F4"] < 0.8  # both patterns are in the held-out episodes
    # pi_f on the paper's o_i errs on at most a fifth of what always guessing the majority does
    assert report["agreement"] >= 0.9 and 1 - report["agreement"] <= 0.2 * (1 - majority)
    assert report["agreement/F8"] >= 0.85 and report["agreement/F4"] >= 0.85
    assert 0.0 <= report["lost/pi_f"] <= 1.0


def test_the_division_policy_artifact_round_trips(
    easy_run: Path, easy_student: Path, tmp_path: Path
) -> None:
    moved = Path(shutil.copytree(easy_student, tmp_path / "moved"))  # a path is no identity
    pi_f, record = imitate.load(easy_run, distill_dir=moved)
    assert record.upstream == {"distill": read_artifact(easy_student).identity()}
    assert record.config["episodes"] == 128 and record.env == EASY.to_dict()
    assert record.network == pi_f.spec() and pi_f.features == "o"  # the paper's input
    tree, _, epoch = load_checkpoint(latest_checkpoint(easy_run))
    assert epoch == 30
    saved = pi_f.state_dict()
    assert saved.keys() == tree["policy"].keys()
    assert all(torch.equal(saved[k], tree["policy"][k]) for k in saved)
    # the loaded pi_f decides in an env like the trained one
    env = FMAEnv(EASY, num_envs=2, seed=9)
    assert LearnedRule(pi_f)(env).shape == (2, 8)
    # evaluate: the agreement report on fresh episodes under the same pi_s
    report = imitate.evaluate(easy_run, easy_student, episodes=8, seed=7)
    assert report.keys() == record.info.keys() and 0.0 <= report["agreement"] <= 1.0


def test_a_mismatched_upstream_or_damaged_artifact_is_refused(easy_run: Path, tmp_path: Path):
    other = make_student(tmp_path / "other", EASY, seed=1)
    with pytest.raises(CheckpointError, match=r"low-level policy.*not the one recorded"):
        imitate.load(easy_run, distill_dir=other)
    damaged = Path(shutil.copytree(easy_run, tmp_path / "damaged"))
    data = bytearray((damaged / WEIGHTS).read_bytes())
    data[-1] ^= 1
    (damaged / WEIGHTS).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"weights\.safetensors is corrupt.*sha256"):
        imitate.load(damaged)
    with pytest.raises(CheckpointError, match="not a directory"):
        imitate.load(tmp_path / "nothing")
    for name, features in (("no_features", None), ("unknown", "beta")):
        bad = Path(shutil.copytree(easy_run, tmp_path / name))
        record = json.loads((bad / RECORD).read_text())
        record["network"]["features"] = features
        (bad / RECORD).write_text(json.dumps(record))
        with pytest.raises(CheckpointError, match=r"artifact\.json.*feature set.*imitate stage"):
            imitate.load(bad)


def test_bad_configs_name_the_field() -> None:
    for field, value in (
        ("batch_size", 0),
        ("epochs", 0),
        ("episodes", 2.5),
        ("lr", math.nan),
        ("hidden_sizes", ()),
        ("checkpoint_every", 0),
        ("features", "beta"),
        ("dagger_rounds", 30),  # every round starts an epoch: at most epochs - 1
        ("dagger_episodes", 0),
    ):
        with pytest.raises(ConfigError, match=rf"ImitateConfig\.{field}="):
            ImitateConfig(**{field: value})
    with pytest.raises(ConfigError, match="valid fields are"):
        ImitateConfig.from_dict({"epoch": 3})


def test_the_labelled_rule_feature_set_round_trips(tmp_path: Path) -> None:
    config = ImitateConfig(episodes=4, heldout_episodes=2, epochs=1, features="o+rule")
    student = make_student(tmp_path / "distill", EASY)
    run = imitate.train(config, student, tmp_path / "imitate", progress=False)
    pi_f, record = imitate.load(run)
    assert pi_f.features == record.network["features"] == "o+rule"
    assert pi_f.in_dim == division_feature_dim(8, 2, "o+rule") == 47
    env = FMAEnv(EASY, num_envs=2, seed=9)
    assert LearnedRule(pi_f)(env).shape == (2, 8)


TINY = ImitateConfig(episodes=8, heldout_episodes=4, epochs=4, batch_size=64, checkpoint_every=1)
TINY_ENV = FMAConfig(episode_length=8, adversary_init_distance=(1.0, 6.0))


def test_the_student_acts_while_the_central_rule_decides(tmp_path: Path) -> None:
    student_dir = make_student(tmp_path / "distill", TINY_ENV)
    run = imitate.train(TINY.replace(epochs=1), student_dir, tmp_path / "imitate", progress=False)
    student, _ = distill.load(student_dir)
    demos = collect_demonstrations(TINY_ENV, actor_policy(student), 4, TINY.seed + 1)
    pi_f = imitate.load(run)[0]
    expected = agreement_report(pi_f, demos, Tables(TINY_ENV))
    # and in pi_f's own closed loop: the same seeds, pi_f deciding
    closed = collect_demonstrations(TINY_ENV, actor_policy(student), 4, TINY.seed + 1, pi_f=pi_f)
    expected |= {
        f"closed/{k}": v for k, v in agreement_report(pi_f, closed, Tables(TINY_ENV)).items()
    }
    recorded = read_artifact(run).info  # held out: 4 episodes of seed + 1 under pi_s
    assert recorded.keys() == expected.keys()
    for key, value in expected.items():
        assert recorded[key] == value or (math.isnan(recorded[key]) and math.isnan(value)), key


def test_closed_loop_demonstrations_follow_pi_f_and_carry_the_rules_labels() -> None:
    always_f4 = Constant([0.0, 1.0])
    demos = collect_demonstrations(EASY, heuristic_policy, 4, seed=3, pi_f=always_f4)
    # h_i ends with the one-hot of the pattern agent i holds: F8 at the reset, then pi_f's F4
    assert bool((demos.h[0, ..., -2:] == torch.tensor([1.0, 0.0])).all())
    assert bool((demos.h[1:, ..., -2:] == torch.tensor([0.0, 1.0])).all())
    # the labels are the central rule's on those states, not pi_f's
    env = FMAEnv(EASY, num_envs=4, seed=3)
    for t in range(EASY.episode_length):
        torch.testing.assert_close(demos.z[t], central_confidence(env.tables, env.state))
        four = torch.full((4, 8), 4)
        env.step(heuristic_policy(env, four), four)
    assert bool((demos.z[1:, ..., 0] == 1).any()) and bool((demos.z[1:, ..., 1] == 1).any())


@pytest.mark.parametrize("rounds", [0, 2])
def test_kill_and_resume_equals_uninterrupted(tmp_path: Path, monkeypatch, rounds: int) -> None:
    config = TINY.replace(dagger_rounds=rounds, dagger_episodes=3)
    student = make_student(tmp_path / "distill", TINY_ENV)
    whole = imitate.train(config, student, tmp_path / "a", False, False)
    if rounds:  # rounds before epochs 2 and 3 (0-based 1, 2): 3 episodes of 8 steps x 8 agents
        state = load_checkpoint(latest_checkpoint(tmp_path / "a"))[0]
        assert state["dagger"]["obs"].shape == (rounds * 3 * 8 * 8, 43)
    saves = {"n": 0}
    real_save = iamappo.common.run.save_checkpoint

    def save_then_die(*args, **kwargs):
        saved = real_save(*args, **kwargs)
        saves["n"] += 1
        if saves["n"] == 2:
            raise KeyboardInterrupt  # the process stops right after epoch 2's checkpoint
        return saved

    monkeypatch.setattr(iamappo.common.run, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        imitate.train(config, student, tmp_path / "b", False, False)
    monkeypatch.setattr(iamappo.common.run, "save_checkpoint", real_save)
    assert not (tmp_path / "b" / RECORD).exists()
    with pytest.raises(TrainingError, match="resume=True"):
        imitate.train(config, student, tmp_path / "b", False, False)
    with pytest.raises(CheckpointError, match="lr"):
        imitate.train(config.replace(lr=1e-4), student, tmp_path / "b", True, False)
    moved = shutil.copytree(student, tmp_path / "moved")  # the student moved: still the same
    resumed = imitate.train(config, moved, tmp_path / "b", True, False)
    for name in (WEIGHTS, RECORD, "metrics.csv"):
        assert (whole / name).read_bytes() == (resumed / name).read_bytes(), name
