"""MAPPO trainer: bootstrapping, first-update ratio, determinism, resume, failure handling."""

import dataclasses
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from iamappo.common.checkpoint import latest_checkpoint, load_checkpoint
from iamappo.common.errors import CheckpointError, ConfigError, TrainingError
from iamappo.common.lock import LOCK
from iamappo.common.networks import gaussian_kl
from iamappo.common.runlog import read_csv
from iamappo.env import FMAConfig, FMAEnv
from iamappo.env.core import TERMS, observe
from iamappo.hierarchy.rules import fixed_rule
from iamappo.mappo import MAPPOConfig
from iamappo.mappo.trainer import (
    EPISODE_COLUMNS,
    MAPPO,
    REWARDS,
    Task,
    clipped_surrogate,
    clipped_value_loss,
    collect_rollout,
    total_reward,
    train,
)

ENV = FMAConfig(episode_length=6)
TINY = MAPPOConfig(
    num_envs=4,
    rollout_steps=5,
    total_env_steps=80,
    update_epochs=2,
    num_minibatches=2,
    hidden_sizes=(16, 16),
    checkpoint_every=1,
)
TASK = Task(division=fixed_rule(8))


def meta(config: MAPPOConfig) -> dict:
    return {"env": ENV.to_dict(), "mappo": config.to_dict()}


def run(tmp: Path, config: MAPPOConfig = TINY, **kw) -> MAPPO:
    return train(ENV, config, TASK, tmp, meta(config), progress=False, **kw)


@pytest.mark.parametrize("credit", ["agent", "team"])
def test_truncation_bootstraps_from_the_final_state_not_the_reset_one(credit: str) -> None:
    # B = N = 8 envs, staggered so that only some envs end at a step: a [B] mask broadcast
    # against [B, N] values along the wrong axis would show here
    config = dataclasses.replace(TINY, num_envs=8, credit=credit)
    env = FMAEnv(ENV, num_envs=8, seed=0)
    env.state.t = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    learner = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, config)
    rollout, finished = collect_rollout(env, learner, TASK, steps=8)  # env 0 ends after step 6
    assert rollout.done[:, 0].tolist() == [False] * 5 + [True] + [False] * 2
    assert rollout.done[5].tolist() == [True, True] + [False] * 6
    assert rollout.value.shape == ((8, 8, 8) if credit == "agent" else (8, 8))
    final_state = observe(ENV, env.tables, finished[-1][1]).state
    with torch.no_grad():
        want = learner.values(final_state)
        next_stored = learner.values(rollout.state[6])
    torch.testing.assert_close(rollout.next_value[5, :2], want[:2])
    assert not torch.allclose(rollout.next_value[5, :2], next_stored[:2])  # not the reset state
    # inside an episode (envs 2-7 at step 5, envs 0-5 at step 2): V of the next stored state
    torch.testing.assert_close(rollout.next_value[5, 2:], next_stored[2:])
    with torch.no_grad():
        torch.testing.assert_close(rollout.next_value[2, :6], learner.values(rollout.state[3])[:6])


def test_the_critic_sees_the_patterns_of_the_step_with_critic_pattern() -> None:
    config = dataclasses.replace(TINY, num_envs=8, critic_pattern=True)
    n = ENV.num_agents
    half = torch.tensor([8] * (n // 2) + [4] * (n // 2))

    def division(env: FMAEnv) -> torch.Tensor:  # F8 at even steps, half the agents F4 at odd
        odd = (env.state.t % 2 == 1).unsqueeze(-1)
        return torch.where(odd, half.expand(env.num_envs, n), torch.full((env.num_envs, n), 8))

    env = FMAEnv(ENV, num_envs=8, seed=0)
    env.state.t = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    learner = MAPPO(ENV.team_obs_dim, ENV.state_dim, n, config)
    rollout, finished = collect_rollout(env, learner, Task(division=division), steps=8)
    assert rollout.state.shape[-1] == ENV.state_dim + n
    t = torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])
    for k in range(8):  # the step's own pattern, over N, after s
        odd = ((t + k) % ENV.episode_length % 2 == 1).unsqueeze(-1)
        want = torch.where(odd, half / n, torch.ones(n))
        torch.testing.assert_close(rollout.state[k, :, ENV.state_dim :], want)
    # an episode's final state: V of s with the pattern held in its last step (env 0: step 5)
    final = finished[-1][1]
    seen = learner.critic_input(observe(ENV, env.tables, final).state, final.pattern)
    assert torch.equal(final.pattern[0], half)
    with torch.no_grad():
        torch.testing.assert_close(rollout.next_value[5, :2], learner.values(seen)[:2])
    without = MAPPO(ENV.team_obs_dim, ENV.state_dim, n, TINY)
    state = torch.randn(3, ENV.state_dim)
    assert torch.equal(without.critic_input(state, half.expand(3, n)), state)


def test_ratio_is_one_on_the_first_minibatch_of_the_first_epoch() -> None:
    config = dataclasses.replace(TINY, update_epochs=1, num_minibatches=1)
    env = FMAEnv(ENV, num_envs=4, seed=0)
    learner = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, config)
    rollout, _ = collect_rollout(env, learner, TASK, steps=5)
    with torch.no_grad():
        logp = learner.actor.log_prob(learner.actor(rollout.obs), rollout.action)
    torch.testing.assert_close(logp, rollout.logp, atol=1e-6, rtol=0)
    stats = learner.update(rollout)
    assert stats["policy/approx_kl"] == pytest.approx(0.0, abs=1e-7)
    assert stats["policy/clip_fraction"] == 0.0


def test_rewards_are_named_shares_of_the_terms() -> None:
    env = FMAEnv(ENV, num_envs=3, seed=1)
    terms = env.step(torch.rand(3, 8, 2) * 2 - 1, env.state.pattern).reward
    torch.testing.assert_close(total_reward(terms).sum(-1), terms.total)
    assert torch.equal(REWARDS["R"](terms), terms.agent[..., :3].sum(-1))
    for k, name in enumerate(TERMS[:3]):
        assert torch.equal(REWARDS[name](terms), terms.agent[..., k]), name
    assert EPISODE_COLUMNS[1:5] == tuple(f"episode/{name}" for name in TERMS)
    split = env.step(torch.zeros(3, 8, 2), torch.full((3, 8), 4)).reward  # two F4 groups apart
    assert bool((split.alternative < 0).all())
    torch.testing.assert_close(REWARDS["R+R_at"](split).sum(-1), split.total + split.alternative)
    for step in (terms, split):
        shaped = REWARDS["R+shape"](step)
        torch.testing.assert_close(shaped, REWARDS["R"](step) + step.shape)
        both = REWARDS["R+split"](step) + step.shape
        torch.testing.assert_close(REWARDS["R+split+shape"](step), both)
        assert bool((step.shape < 0).all())  # no jittered group sits exactly on its template


def test_any_callable_can_pick_the_patterns(tmp_path: Path) -> None:
    # the trainer knows no division rule: a plain function of the env gives the same run
    def all_in_f8(env: FMAEnv) -> torch.Tensor:
        return torch.full_like(env.state.pattern, 8)

    a = run(tmp_path / "rule")
    b = train(ENV, TINY, Task(all_in_f8), tmp_path / "fn", meta(TINY), progress=False)
    for key, value in a.actor.state_dict().items():
        assert torch.equal(value, b.actor.state_dict()[key]), key


def test_two_seeded_runs_are_bit_identical(tmp_path: Path) -> None:
    a = run(tmp_path / "a")
    b = run(tmp_path / "b")
    for key, value in a.actor.state_dict().items():
        assert torch.equal(value, b.actor.state_dict()[key]), key
    for key, value in a.critic.state_dict().items():
        assert torch.equal(value, b.critic.state_dict()[key]), key
    la, lb = read_csv(tmp_path / "a" / "metrics.csv"), read_csv(tmp_path / "b" / "metrics.csv")
    assert la["loss/policy"] == lb["loss/policy"] and la["episode/R"] == lb["episode/R"]
    c = run(tmp_path / "c", dataclasses.replace(TINY, seed=1))
    assert not torch.equal(a.actor.log_std, c.actor.log_std) or not torch.equal(
        next(iter(a.critic.parameters())), next(iter(c.critic.parameters()))
    )


def test_checkpoint_round_trip_holds_every_learning_tensor(tmp_path: Path) -> None:
    learner = run(tmp_path)
    tree, saved, step = load_checkpoint(latest_checkpoint(tmp_path))
    assert step == TINY.num_iterations and saved["metrics"]["env_steps"] == 80
    assert saved["run"] == meta(TINY)  # what a resume is compared with
    fresh = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY)
    fresh.load_tree(tree["learner"])
    for name in ("actor", "critic", "value_norm"):
        want, got = getattr(learner, name).state_dict(), getattr(fresh, name).state_dict()
        assert all(torch.equal(want[k], got[k]) for k in want), name
    assert torch.equal(fresh.action_rng.get_state(), learner.action_rng.get_state())
    state_a = learner.actor_opt.state_dict()["state"]
    state_b = fresh.actor_opt.state_dict()["state"]
    assert all(torch.equal(state_a[i]["exp_avg_sq"], state_b[i]["exp_avg_sq"]) for i in state_a)


def test_resume_under_another_configuration_is_refused(tmp_path: Path) -> None:
    run(tmp_path, dataclasses.replace(TINY, total_env_steps=40))
    # the budget is part of the run's identity (it sets the learning-rate schedule)
    with pytest.raises(CheckpointError, match="total_env_steps"):
        run(tmp_path, TINY, resume=True)


KILLED = MAPPOConfig(
    num_envs=8,
    rollout_steps=10,
    total_env_steps=8 * 10 * 40,
    update_epochs=4,
    num_minibatches=2,
    hidden_sizes=(32, 32),
    checkpoint_every=1,
)
"""The run of the kill test: 40 iterations, a checkpoint after each."""


@pytest.mark.usefixtures("one_thread")
def test_kill_and_resume_equals_uninterrupted(tmp_path: Path) -> None:
    script = textwrap.dedent(
        f"""
        import sys, torch
        torch.set_num_threads(1)
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_mappo import ENV, KILLED, TASK, meta
        from iamappo.mappo.trainer import train
        train(ENV, KILLED, TASK, sys.argv[1], meta(KILLED), resume=True, progress=False)
        """
    )
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # the uninterrupted run here, on one thread as the processes: the same numbers
    train(ENV, KILLED, TASK, tmp_path / "whole", meta(KILLED), progress=False)
    victim = subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "killed")], env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        ckpt = latest_checkpoint(tmp_path / "killed")
        if ckpt is not None and load_checkpoint(ckpt)[2] >= 5:
            break
        time.sleep(0.05)
    victim.send_signal(signal.SIGKILL)
    victim.wait()
    killed_at = load_checkpoint(latest_checkpoint(tmp_path / "killed"))[2]
    assert 5 <= killed_at < 40, "the run was not interrupted mid-way"
    subprocess.run([sys.executable, "-c", script, str(tmp_path / "killed")], check=True, env=env)
    a, _, step_a = load_checkpoint(latest_checkpoint(tmp_path / "whole"))
    b, _, step_b = load_checkpoint(latest_checkpoint(tmp_path / "killed"))
    assert step_a == step_b == 40
    for part in ("actor", "critic", "actor_opt", "value_norm"):
        flat_a, flat_b = _tensors(a["learner"][part]), _tensors(b["learner"][part])
        assert flat_a.keys() == flat_b.keys()
        assert all(torch.equal(flat_a[k], flat_b[k]) for k in flat_a), part
    rows_a = read_csv(tmp_path / "whole" / "metrics.csv")
    rows_b = read_csv(tmp_path / "killed" / "metrics.csv")
    assert rows_a["step"] == rows_b["step"] == [float(i) for i in range(1, 41)]
    assert rows_a["loss/value"] == rows_b["loss/value"]


def _tensors(tree, prefix: str = "") -> dict[str, torch.Tensor]:
    if isinstance(tree, torch.Tensor):
        return {prefix: tree}
    if isinstance(tree, dict):
        out = {}
        for k, v in tree.items():
            out |= _tensors(v, f"{prefix}/{k}")
        return out
    return {}


def test_non_finite_loss_stops_with_a_clear_error_and_keeps_the_last_good_checkpoint(
    tmp_path: Path,
) -> None:
    calls = {"n": 0}

    def poisoned(terms):
        calls["n"] += 1
        return total_reward(terms) * (math.nan if calls["n"] > 2 * TINY.rollout_steps else 1.0)

    with pytest.raises(TrainingError, match=r"non-finite loss.*last good checkpoint"):
        train(ENV, TINY, Task(fixed_rule(8), poisoned), tmp_path, meta(TINY), progress=False)
    tree, _, step = load_checkpoint(latest_checkpoint(tmp_path))
    assert step == 2
    assert all(torch.isfinite(v).all() for v in tree["learner"]["actor"].values())


def test_a_reward_of_the_wrong_shape_is_refused(tmp_path: Path) -> None:
    def per_env(terms):  # the old [B] contract
        return terms.total

    with pytest.raises(TrainingError, match=r"shape \(4,\).*\[B, N\]"):
        train(ENV, TINY, Task(fixed_rule(8), per_env), tmp_path, meta(TINY), progress=False)


def test_a_run_directory_is_not_overwritten_without_resume(tmp_path: Path) -> None:
    run(tmp_path)
    with pytest.raises(TrainingError, match="already holds a run"):
        run(tmp_path)
    # the trainer writes checkpoints and logs only: the stage that called it writes the artifact
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        LOCK,  # the run directory's lock (common.lock)
        "checkpoints",
        "metrics.csv",
        "tensorboard",
    ]


def test_a_tiny_run_on_an_easy_task_improves_the_return(tmp_path: Path) -> None:
    # a pursuer that stands still in the middle of the F8: the swarm must learn to move off it
    easy = FMAConfig.task(
        "mpe-0.1s",
        episode_length=50,
        adversary_policy="stationary",
        adversary_init_distance=(0.0, 0.3),
    )
    config = MAPPOConfig(
        num_envs=16,
        rollout_steps=50,
        total_env_steps=16 * 50 * 12,
        hidden_sizes=(32, 32),
        checkpoint_every=100,
    )
    train(easy, config, TASK, tmp_path, {"easy": True}, progress=False)
    returns = [r for r in read_csv(tmp_path / "metrics.csv")["episode/R"] if not math.isnan(r)]
    first, last = sum(returns[:3]) / 3, sum(returns[-3:]) / 3
    assert first < -3000  # the untrained swarm sits on the pursuer
    assert last > 0.6 * first  # the penalty fell by at least 40 % in 12 updates


def test_held_std_and_frozen_input_statistics_survive_training(tmp_path: Path) -> None:
    start = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY).actor
    start.obs_norm.update(torch.randn(50, ENV.team_obs_dim) * 3 + 1)
    initial = {k: v.clone() for k, v in start.state_dict().items()}
    config = dataclasses.replace(
        TINY, learn_std=False, init_log_std=-1.5, update_obs_norm=False, checkpoint_every=4
    )
    learner = run(tmp_path / "held", config, init_actor=start.state_dict())
    actor = learner.actor.state_dict()
    assert torch.equal(actor["log_std"], torch.full((2,), -1.5))
    for key in ("obs_norm.mean", "obs_norm.var", "obs_norm.count"):
        assert torch.equal(actor[key], initial[key]), key
    assert not torch.equal(actor["mean.net.0.weight"], initial["mean.net.0.weight"])
    # the defaults learn the std and move the statistics
    learner = run(tmp_path / "free", dataclasses.replace(TINY, checkpoint_every=4))
    assert not torch.equal(learner.actor.log_std.detach(), torch.full((2,), TINY.init_log_std))
    assert float(learner.actor.obs_norm.count) > 1.0


# ---- the losses against hand-computed numbers (an oracle for the clipping) ----
EPS = 0.2
F64 = torch.float64


def test_the_clipped_surrogate_matches_hand_computed_numbers() -> None:
    # loss = -min(r A, clip(r, 1 - eps, 1 + eps) A), eps = 0.2, computed by hand
    cases = [  # (ratio, advantage, loss, d loss / d ratio)
        (1.1, 1.0, -1.1, -1.0),  # inside the clip range: r A
        (0.9, -1.0, 0.9, 1.0),  # inside, negative advantage
        (1.5, 2.0, -2.4, 0.0),  # above, A > 0: clipped to 1.2 A, no gradient
        (0.5, 1.0, -0.5, -1.0),  # below, A > 0: the unclipped r A is the pessimistic one
        (1.5, -1.0, 1.5, 1.0),  # above, A < 0: the unclipped r A is the pessimistic one
        (0.5, -2.0, 1.6, 0.0),  # below, A < 0: clipped to 0.8 A, no gradient
        (1.2, 1.0, -1.2, -1.0),  # on the upper bound
        (0.7, -1.0, 0.8, 0.0),  # below the lower bound 0.8, A < 0: clipped
    ]
    ratio = torch.tensor([c[0] for c in cases], dtype=F64, requires_grad=True)
    adv = torch.tensor([c[1] for c in cases], dtype=F64)
    loss = clipped_surrogate(ratio, adv, EPS)
    assert loss.shape == ratio.shape  # per sample
    assert torch.allclose(loss, torch.tensor([c[2] for c in cases], dtype=F64), atol=1e-12)
    loss.sum().backward()
    assert torch.allclose(ratio.grad, torch.tensor([c[3] for c in cases], dtype=F64))


def test_the_clipped_surrogate_shares_a_team_advantage_across_agents() -> None:
    ratio = torch.tensor([[1.5, 0.5], [1.0, 1.3]], dtype=F64)  # [M = 2 envs, N = 2 agents]
    adv = torch.tensor([[1.0], [-2.0]], dtype=F64)  # [M, 1]: one advantage per env
    want = torch.tensor([[-1.2, -0.5], [2.0, 2.6]], dtype=F64)
    assert torch.allclose(clipped_surrogate(ratio, adv, EPS), want, atol=1e-12)


def test_the_clipped_value_loss_matches_hand_computed_numbers() -> None:
    # loss = 1/2 max((v - t)^2, (v_old + clip(v - v_old, -eps, eps) - t)^2), eps = 0.2
    cases = [  # (v, v_old, target, loss)
        (1.1, 1.0, 2.0, 0.405),  # inside the clip: (1.1 - 2)^2 / 2
        (1.5, 1.0, 2.0, 0.32),  # above, moving towards t: the clipped 1.2 is further, (0.8)^2/2
        (1.5, 1.0, 1.0, 0.125),  # above, past t: the unclipped is further, (0.5)^2/2
        (0.5, 1.0, 0.0, 0.32),  # below, towards t: clipped 0.8, (0.8)^2/2
        (0.5, 1.0, 2.0, 1.125),  # below, away from t: unclipped, (1.5)^2/2
        (0.9, 1.0, 0.9, 0.0),  # on the target
    ]
    v = torch.tensor([c[0] for c in cases], dtype=F64, requires_grad=True)
    v_old = torch.tensor([c[1] for c in cases], dtype=F64)
    target = torch.tensor([c[2] for c in cases], dtype=F64)
    loss = clipped_value_loss(v, v_old, target, EPS)
    assert loss.shape == v.shape  # per sample
    assert torch.allclose(loss, torch.tensor([c[3] for c in cases], dtype=F64), atol=1e-12)
    loss.sum().backward()  # where the clipped term wins, v gets no gradient
    assert torch.allclose(v.grad, torch.tensor([-0.9, 0.0, 0.5, 0.0, -1.5, 0.0], dtype=F64))


def test_the_trainer_uses_the_tested_losses(tmp_path: Path, monkeypatch) -> None:
    import iamappo.mappo.trainer as trainer

    calls = {"surrogate": 0, "value": 0}

    def counted(name, loss):
        def wrapper(*args):
            calls[name] += 1
            return loss(*args)

        return wrapper

    monkeypatch.setattr(trainer, "clipped_surrogate", counted("surrogate", clipped_surrogate))
    monkeypatch.setattr(trainer, "clipped_value_loss", counted("value", clipped_value_loss))
    run(tmp_path, dataclasses.replace(TINY, total_env_steps=20))
    # one iteration: update_epochs x num_minibatches minibatches, each through both losses
    assert calls == {"surrogate": 4, "value": 4}


def _split_partner(c: int, value: float):
    """A partner that plays a constant action for every agent not in pattern ``c``."""

    def partner(h: torch.Tensor, pattern: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        action = torch.full((*pattern.shape, 2), value)
        return action, pattern == c

    return partner


def test_a_partner_plays_the_agent_steps_the_learner_does_not() -> None:
    # the learner plays F8 agents only; the fixed rule pins every agent to F4: the partner
    # plays everything, so the env moves exactly as under the partner's constant action
    task = Task(division=fixed_rule(4), partner=_split_partner(8, 1.0))
    env = FMAEnv(ENV, num_envs=3, seed=4)
    twin = FMAEnv(ENV, num_envs=3, seed=4)
    learner = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY)
    rollout, _ = collect_rollout(env, learner, task, steps=3)
    pinned = torch.full((3, ENV.num_agents), 4, dtype=torch.long)
    for _ in range(3):
        twin.step(torch.ones(3, ENV.num_agents, 2), pinned)
    torch.testing.assert_close(env.state.p, twin.state.p)
    assert rollout.acts is not None and not rollout.acts.any()
    # the record keeps the learner's own samples, so its ratios stay those of its policy
    with torch.no_grad():
        logp = learner.actor.log_prob(learner.actor(rollout.obs), rollout.action)
    torch.testing.assert_close(logp, rollout.logp, atol=1e-6, rtol=0)
    # nothing of the learner's was played: its policy's layers get no gradient at all
    before = {k: v.clone() for k, v in learner.actor.mean.state_dict().items()}
    learner.update(rollout)
    for key, value in learner.actor.mean.state_dict().items():
        assert torch.equal(value, before[key]), key


def test_a_partner_that_leaves_every_step_to_the_learner_changes_nothing() -> None:
    plain, partnered = (
        MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY) for _ in range(2)
    )
    tasks = (TASK, Task(division=fixed_rule(8), partner=_split_partner(8, 1.0)))
    rollouts = [
        collect_rollout(FMAEnv(ENV, num_envs=4, seed=2), learner, task, steps=5)[0]
        for learner, task in zip((plain, partnered), tasks, strict=True)
    ]
    assert rollouts[1].acts is not None and rollouts[1].acts.all()
    torch.testing.assert_close(rollouts[0].reward, rollouts[1].reward)
    for learner, rollout in zip((plain, partnered), rollouts, strict=True):
        learner.update(rollout)
    for (key, a), b in zip(
        plain.actor.state_dict().items(), partnered.actor.state_dict().values(), strict=True
    ):
        torch.testing.assert_close(a, b, msg=key)


def _scored(scores: list[float]):
    """A select function that returns ``scores`` in turn and keeps each actor it scored."""
    seen: list[dict[str, torch.Tensor]] = []

    def select(actor) -> float:
        seen.append({k: v.detach().clone() for k, v in actor.state_dict().items()})
        return scores[len(seen) - 1]

    return select, seen


def test_selection_returns_the_best_scored_actor_and_leaves_the_training_as_it_was(
    tmp_path: Path,
) -> None:
    plain = run(tmp_path / "plain")  # 4 iterations
    select, seen = _scored([-5.0, -3.0, -1.0, -2.0])
    chosen = run(tmp_path / "chosen", select=select, select_every=2)
    # scored at the start, after iteration 2 and after 4 (the last): a fourth is never asked for
    assert len(seen) == 3
    rows = read_csv(tmp_path / "chosen" / "metrics.csv")
    assert rows["select/R"][1] == -3.0 and rows["select/R"][3] == -1.0
    assert math.isnan(rows["select/R"][0]) and math.isnan(rows["select/R"][2])
    # the best score came last: the returned actor is the last iterate, the same as unselected
    assert chosen.selected == {"step": 4, "score": -1.0}
    assert all(torch.equal(v, plain.actor.state_dict()[k]) for k, v in seen[2].items())
    assert all(torch.equal(v, seen[2][k]) for k, v in chosen.actor.state_dict().items())
    assert rows["loss/policy"] == read_csv(tmp_path / "plain" / "metrics.csv")["loss/policy"]
    for scores, step in (([-5.0, -1.0, -3.0], 2), ([0.0, -1.0, -3.0], 0)):
        select, seen = _scored(scores)
        picked = run(tmp_path / f"picked{step}", select=select, select_every=2)
        assert picked.selected == {"step": step, "score": max(scores)}
        weights = picked.actor.state_dict()
        assert all(torch.equal(v, seen[step // 2][k]) for k, v in weights.items())
        assert not all(torch.equal(v, seen[2][k]) for k, v in weights.items())
        critic = picked.critic.state_dict()  # the critic trained on, as without selection
        assert all(torch.equal(v, critic[k]) for k, v in plain.critic.state_dict().items())


def _crash_after(scores: list[float]):
    """A select function that returns ``scores`` in turn, then raises (a killed run)."""
    given = iter(scores)

    def select(actor) -> float:
        value = next(given, None)
        if value is None:
            raise RuntimeError("killed")
        return value

    return select


def test_selection_survives_a_crash_and_a_resume(tmp_path: Path) -> None:
    select, seen = _scored([-6.0, -1.0, -5.0, -4.0, -2.0])
    whole = run(tmp_path / "whole", select=select, select_every=1)
    with pytest.raises(RuntimeError, match="killed"):  # in iteration 3, after checkpoint 2
        run(tmp_path / "resumed", select=_crash_after([-6.0, -1.0, -5.0]), select_every=1)
    rest = iter([-4.0, -2.0])  # a resumed run does not score its start again
    resumed = run(
        tmp_path / "resumed", select=lambda actor: next(rest), select_every=1, resume=True
    )
    assert whole.selected == resumed.selected == {"step": 1, "score": -1.0}
    for key, value in whole.actor.state_dict().items():  # iteration 1's, in both
        assert torch.equal(value, seen[1][key]) and torch.equal(
            resumed.actor.state_dict()[key], value
        )


def _rescored(seen: list[dict[str, torch.Tensor]], by_call: list[float]):
    """A rescore function that gives the actor the select function scored ``i``-th (in
    ``seen``) the score ``by_call[i]``, and records which it was asked for."""
    asked: list[int] = []

    def rescore(actor) -> float:
        weights = actor.state_dict()
        i = next(i for i, w in enumerate(seen) if all(torch.equal(weights[k], w[k]) for k in w))
        asked.append(i)
        return by_call[i]

    return rescore, asked


def test_rescoring_keeps_the_best_of_the_top_scored_by_the_second_score(tmp_path: Path) -> None:
    # 4 iterations scored after each: start -5, then -1, -4, -2, -3; the top 3 are iterates
    # 1, 3 and 4 (in that order), and the second score prefers iterate 4
    select, seen = _scored([-5.0, -1.0, -4.0, -2.0, -3.0])
    rescore, asked = _rescored(seen, [0.0, -9.0, 0.0, -8.0, -7.0])
    learner = run(tmp_path / "top", select=select, select_every=1, rescore=rescore, rescore_top=3)
    assert asked == [1, 3, 4]  # only the top 3, the best-scored first; the start never
    assert learner.selected == {
        "step": 4,
        "score": -3.0,
        "rescored": -7.0,
        "candidates": [
            {"step": 1, "score": -1.0, "rescored": -9.0},
            {"step": 3, "score": -2.0, "rescored": -8.0},
            {"step": 4, "score": -3.0, "rescored": -7.0},
        ],
    }
    assert all(torch.equal(v, seen[4][k]) for k, v in learner.actor.state_dict().items())
    # a tie of the second score keeps the better-scored first; rescore_top=1 is the selection
    select, seen = _scored([-5.0, -1.0, -4.0, -2.0, -3.0])
    rescore, _ = _rescored(seen, [0.0, -7.0, 0.0, -7.0, -7.0])
    tie = run(tmp_path / "tie", select=select, select_every=1, rescore=rescore, rescore_top=3)
    assert (tie.selected["step"], tie.selected["rescored"]) == (1, -7.0)
    select, seen = _scored([-5.0, -1.0, -4.0, -2.0, -3.0])
    rescore, asked = _rescored(seen, [0.0, -9.0, 0.0, -8.0, -7.0])
    one = run(tmp_path / "one", select=select, select_every=1, rescore=rescore, rescore_top=1)
    assert asked == [1] and one.selected["step"] == 1
    with pytest.raises(ValueError, match="rescore_top=2"):
        run(tmp_path / "a", select=select, select_every=1, rescore_top=2)
    with pytest.raises(ValueError, match="rescore_top=0"):
        run(tmp_path / "b", select=select, select_every=1, rescore=rescore)
    with pytest.raises(ValueError, match="rescore_top=1"):
        run(tmp_path / "c", rescore=rescore, rescore_top=1)


def test_rescoring_candidates_survive_a_crash_and_a_resume(tmp_path: Path) -> None:
    scores = [-6.0, -1.0, -5.0, -4.0, -2.0]
    select, seen = _scored(scores)
    rescore, _ = _rescored(seen, [0.0, -9.0, 0.0, 0.0, -3.0])
    whole = run(tmp_path / "whole", select=select, select_every=1, rescore=rescore, rescore_top=2)
    assert (whole.selected["step"], whole.selected["rescored"]) == (4, -3.0)
    with pytest.raises(RuntimeError, match="killed"):  # in iteration 3, after checkpoint 2
        run(
            tmp_path / "resumed",
            select=_crash_after(scores[:3]),
            select_every=1,
            rescore=rescore,
            rescore_top=2,
        )
    rest = iter(scores[3:])  # iteration 1, kept from before the crash, is still a candidate
    resumed = run(
        tmp_path / "resumed",
        select=lambda actor: next(rest),
        select_every=1,
        rescore=rescore,
        rescore_top=2,
        resume=True,
    )
    assert resumed.selected == whole.selected
    for key, value in whole.actor.state_dict().items():
        assert torch.equal(value, seen[4][key]) and torch.equal(
            resumed.actor.state_dict()[key], value
        )


def test_selection_needs_a_function_and_a_positive_period(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="select_every"):
        run(tmp_path / "a", select_every=2)
    with pytest.raises(ValueError, match="select_every"):
        run(tmp_path / "b", select=lambda actor: 0.0)


# ---- init_kl_coef: a KL term that keeps the policy near the actor it started from ----
def test_the_gaussian_kl_matches_torch_distributions() -> None:
    gen = torch.Generator().manual_seed(0)
    mean0, mean1 = torch.randn(5, 3, 2, generator=gen), torch.randn(5, 3, 2, generator=gen)
    log_std0, log_std1 = torch.tensor([-2.3, 0.4]), torch.tensor([-1.0, 0.1])
    want = torch.distributions.kl_divergence(
        torch.distributions.Normal(mean0, log_std0.exp()),
        torch.distributions.Normal(mean1, log_std1.exp()),
    ).sum(-1)
    torch.testing.assert_close(gaussian_kl(mean0, log_std0, mean1, log_std1), want)
    same = gaussian_kl(mean0, log_std0, mean0, log_std0)
    torch.testing.assert_close(same, torch.zeros(5, 3))
    # equal stds: ||mean0 - mean1||^2 / (2 std^2)
    half = gaussian_kl(
        torch.zeros(2), torch.full((2,), -1.0), torch.ones(2), torch.full((2,), -1.0)
    )
    torch.testing.assert_close(half, torch.tensor(2 / (2 * math.exp(-2.0))))


def _kl_to(actor, start, obs: torch.Tensor) -> float:
    with torch.no_grad():
        return float(gaussian_kl(start(obs), start.log_std, actor(obs), actor.log_std).mean())


def test_init_kl_coef_keeps_the_actor_near_the_one_it_started_from(tmp_path: Path) -> None:
    start = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY).actor
    with torch.no_grad():
        start.mean.net[-1].weight.mul_(100)  # a start far from what this task's PPO learns
    env = FMAEnv(ENV, num_envs=64, seed=1)
    obs = env.observe_team(torch.full((64, ENV.num_agents), 8))[0]  # the task's own states
    config = dataclasses.replace(
        TINY, total_env_steps=400, actor_lr=3e-3, learn_std=False, update_obs_norm=False
    )
    drifts = {}
    for coef in (0.0, 1.0, 100.0):
        learner = run(
            tmp_path / str(coef),
            dataclasses.replace(config, init_kl_coef=coef),
            init_actor=start.state_dict(),
        )
        drifts[coef] = _kl_to(learner.actor, start, obs)
        rows = read_csv(tmp_path / str(coef) / "metrics.csv")
        assert ("policy/kl_init" in rows) == (coef > 0)
        if coef > 0:  # the mean of the updates' terms: > 0 once the first step moved pi
            assert all(k > 0 for k in rows["policy/kl_init"])
    assert drifts[0.0] > 10 * drifts[1.0] > 100 * drifts[100.0] > 0


def test_the_kl_term_is_of_pi_init_to_pi_over_the_learner_agent_steps() -> None:
    config = dataclasses.replace(TINY, init_kl_coef=1.0, actor_lr=1e-12, update_epochs=1)
    learner = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, config)
    learner.hold_init()
    actor, init = learner.actor, learner.init_actor
    with torch.no_grad():  # pi moves off pi_init: a smaller std, means that depend on the input
        actor.log_std.fill_(-1.0)
        actor.mean.net[-1].weight.mul_(100)
    rollout, _ = collect_rollout(FMAEnv(ENV, num_envs=4, seed=2), learner, TASK, steps=5)
    rollout.acts = torch.zeros(rollout.logp.shape, dtype=torch.bool)
    rollout.acts[..., :3] = True  # the learner's agent-steps: the same count in every minibatch
    with torch.no_grad():
        mean, mean_init = actor(rollout.obs), init(rollout.obs)
        each = gaussian_kl(mean_init, init.log_std, mean, actor.log_std)
        reverse = gaussian_kl(mean, actor.log_std, mean_init, init.log_std)
    want = float(each[..., :3].mean())
    got = learner.update(rollout)["policy/kl_init"]  # at lr 1e-12 the actor stays as it was
    assert got == pytest.approx(want, rel=1e-4)
    # the direction and the mask are told apart on these numbers
    assert abs(float(reverse[..., :3].mean()) - want) > 0.1 * want
    assert abs(float(each.mean()) - want) > 0.01 * want


def test_init_kl_coef_holds_the_initial_actor_across_a_resume(tmp_path: Path) -> None:
    start = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY).actor
    with torch.no_grad():  # not the learner's own initial actor: init_actor must be loaded
        start.mean.net[-1].weight.mul_(100)
    config = dataclasses.replace(TINY, init_kl_coef=1.0)
    whole = run(tmp_path / "whole", config, init_actor=start.state_dict())
    calls = iter(range(3))

    def crash_in_iteration_three(actor) -> float:
        if next(calls, None) is None:
            raise RuntimeError("killed")
        return 0.0

    with pytest.raises(RuntimeError, match="killed"):
        run(
            tmp_path / "resumed",
            config,
            init_actor=start.state_dict(),
            select=crash_in_iteration_three,
            select_every=1,
        )
    resumed = run(
        tmp_path / "resumed",
        config,
        init_actor=start.state_dict(),
        select=lambda actor: 0.0,
        select_every=1,
        resume=True,
    )
    last = load_checkpoint(latest_checkpoint(tmp_path / "resumed"))[0]["learner"]["actor"]
    for key, value in whole.actor.state_dict().items():  # (selection keeps an earlier actor)
        assert torch.equal(value, last[key]), key
    assert resumed.selected == {"step": 0, "score": 0.0}
    rows = read_csv(tmp_path / "resumed" / "metrics.csv")
    assert rows["policy/kl_init"] == read_csv(tmp_path / "whole" / "metrics.csv")["policy/kl_init"]


def test_init_kl_coef_needs_an_initial_actor(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"init_kl_coef=0.5 .* set init_kl_coef to 0"):
        run(tmp_path, dataclasses.replace(TINY, init_kl_coef=0.5))
    with pytest.raises(ConfigError, match="init_kl_coef"):
        MAPPOConfig(init_kl_coef=-1.0)


def test_select_restart_goes_on_from_the_best_actor_after_a_worse_score(tmp_path: Path) -> None:
    plain = run(tmp_path / "plain", dataclasses.replace(TINY, keep_checkpoints=10))
    select, seen = _scored([-5.0, -1.0, -3.0, -4.0, -2.0])
    config = dataclasses.replace(TINY, keep_checkpoints=10)
    learner = run(tmp_path / "restart", config, select=select, select_every=1, select_restart=True)
    assert learner.selected == {"step": 1, "score": -1.0}

    def actor_at(root: Path, step: int) -> dict[str, torch.Tensor]:
        (path,) = (root / "checkpoints").glob(f"step_*{step}")
        return load_checkpoint(path)[0]["learner"]["actor"]

    base, restart = tmp_path / "plain", tmp_path / "restart"
    # iteration 1 scored best, and trained on as without restarts
    assert all(torch.equal(v, actor_at(base, 1)[k]) for k, v in actor_at(restart, 1).items())
    # iterations 2 and 3 scored worse: each is replaced by iteration 1's actor
    for step in (2, 3):
        assert all(torch.equal(v, seen[1][k]) for k, v in actor_at(restart, step).items())
    # the update after a restart starts from iteration 1's actor, not from the scored iterate
    assert not all(torch.equal(v, actor_at(base, 3)[k]) for k, v in seen[3].items())
    assert not all(torch.equal(v, plain.actor.state_dict()[k]) for k, v in seen[4].items())
    with pytest.raises(ValueError, match="select_restart"):
        run(tmp_path / "none", select_restart=True)


def test_an_update_without_the_actor_trains_only_the_critic() -> None:
    env = FMAEnv(ENV, num_envs=4, seed=0)
    learner = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY)
    actor = {k: v.clone() for k, v in learner.actor.state_dict().items()}
    critic = {k: v.clone() for k, v in learner.critic.state_dict().items()}
    rollout, _ = collect_rollout(env, learner, TASK, steps=5)
    stats = learner.update(rollout, train_actor=False)
    assert all(torch.equal(v, actor[k]) for k, v in learner.actor.state_dict().items())
    assert not torch.equal(
        learner.critic.state_dict()["value.net.0.weight"], critic["value.net.0.weight"]
    )
    assert learner.actor_opt.state_dict()["state"] == {}
    # the actor did not move, so every ratio of every minibatch is 1
    assert stats["policy/approx_kl"] == pytest.approx(0.0, abs=1e-7)
    assert stats["policy/clip_fraction"] == 0.0


def test_critic_warmup_holds_the_actor_for_its_iterations_then_trains_it(tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, total_env_steps=120, critic_warmup=3)  # 6 iterations
    start = MAPPO(ENV.team_obs_dim, ENV.state_dim, ENV.num_agents, TINY).actor
    learner = run(tmp_path / "warm", config, init_actor=start.state_dict())
    kl = read_csv(tmp_path / "warm" / "metrics.csv")["policy/approx_kl"]
    assert kl[:3] == pytest.approx([0.0] * 3, abs=1e-7)
    assert kl[3] > 1e-6  # the first iteration that trains the actor
    assert not torch.equal(
        learner.actor.state_dict()["mean.net.0.weight"], start.state_dict()["mean.net.0.weight"]
    )
    # without the warm-up the actor moves from the first iteration on
    run(tmp_path / "cold", dataclasses.replace(config, critic_warmup=0))
    assert read_csv(tmp_path / "cold" / "metrics.csv")["policy/approx_kl"][0] > 1e-6


@pytest.mark.parametrize("warmup", [-1, 6])
def test_a_critic_warmup_outside_the_run_is_refused(warmup: int) -> None:
    with pytest.raises(ConfigError, match=r"critic_warmup.*\[0, 6\)"):
        dataclasses.replace(TINY, total_env_steps=120, critic_warmup=warmup)
