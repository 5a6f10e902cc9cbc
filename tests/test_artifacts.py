"""Stage artifacts: exact round trips; missing, corrupt and mismatched files refused; no pickle."""

import json
import pickle
from pathlib import Path

import pytest
import torch

from iamappo.common.artifact import (
    POLICY_FILE,
    POLICY_META,
    actor_spec,
    artifact_id,
    check_upstream,
    load_actor,
    save_actor,
)
from iamappo.common.checkpoint import CheckpointError
from iamappo.common.networks import GaussianActor
from iamappo.env import FMAConfig

ENV = FMAConfig()
META = {"stage": "teacher", "env": ENV.to_dict(), "config": {"hidden": (8, 4), "lr": 1e-3}}


def trained_looking_actor(seed: int = 0) -> GaussianActor:
    """An actor whose every tensor differs from a fresh one's (weights, log std, statistics)."""
    torch.manual_seed(seed)
    actor = GaussianActor(ENV.team_obs_dim, 2, (8, 4), init_log_std=-0.5)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn_like(p))
    actor.obs_norm.update(torch.randn(50, ENV.team_obs_dim) * 3 + 1)
    return actor


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return save_actor(tmp_path / "run", trained_looking_actor(), META)


def test_round_trip_is_exact(saved: Path) -> None:
    original = trained_looking_actor()
    actor, meta = load_actor(saved)
    want, got = original.state_dict(), actor.state_dict()
    assert want.keys() == got.keys()
    for key in want:
        assert want[key].dtype == got[key].dtype and torch.equal(want[key], got[key]), key
    obs = torch.randn(7, 3, ENV.team_obs_dim) * 4
    with torch.no_grad():
        assert torch.equal(original(obs), actor(obs))
    assert meta == json.loads(json.dumps(META))  # tuples come back as lists
    assert actor_spec(actor) == {"obs_dim": ENV.team_obs_dim, "act_dim": 2, "hidden_sizes": [8, 4]}


def test_saving_again_replaces_atomically_and_leaves_no_temporaries(saved: Path) -> None:
    other = trained_looking_actor(seed=1)
    save_actor(saved, other, META)
    assert sorted(p.name for p in saved.iterdir()) == [POLICY_META, POLICY_FILE]
    actor, _ = load_actor(saved)
    assert torch.equal(actor.log_std, other.log_std)


def test_the_stage_is_checked(saved: Path) -> None:
    assert load_actor(saved, stage="teacher")[1]["stage"] == "teacher"
    assert load_actor(saved, stage=("student", "teacher"))[1]["stage"] == "teacher"
    with pytest.raises(CheckpointError, match=r"holds a 'teacher' artifact, not a student"):
        load_actor(saved, stage="student")


@pytest.mark.parametrize("name", [POLICY_FILE, POLICY_META])
def test_a_missing_file_is_refused(saved: Path, name: str) -> None:
    (saved / name).unlink()
    with pytest.raises(CheckpointError, match=rf"{name} is missing.*train the stage first"):
        load_actor(saved)


def test_a_missing_directory_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="is not a directory"):
        load_actor(tmp_path / "nowhere", stage="student")


def test_a_flipped_byte_is_refused_as_corrupt(saved: Path) -> None:
    data = bytearray((saved / POLICY_FILE).read_bytes())
    data[-3] ^= 0x01
    (saved / POLICY_FILE).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{POLICY_FILE} is corrupt.*sha256"):
        load_actor(saved)
    with pytest.raises(CheckpointError, match="is corrupt"):
        artifact_id(saved)


def test_weights_of_another_run_are_refused(saved: Path, tmp_path: Path) -> None:
    # a complete artifact of another network, whose weights file is copied over this one's
    other = save_actor(tmp_path / "other", GaussianActor(ENV.team_obs_dim, 2, (5,), 0.0), META)
    (saved / POLICY_FILE).write_bytes((other / POLICY_FILE).read_bytes())
    with pytest.raises(CheckpointError, match="corrupt or from another run"):
        load_actor(saved)
    # ... and with the sha256 edited to match: the shapes do not fit the recorded network
    doc = json.loads((saved / POLICY_META).read_text())
    doc["weights_sha256"] = json.loads((other / POLICY_META).read_text())["weights_sha256"]
    (saved / POLICY_META).write_text(json.dumps(doc))
    with pytest.raises(CheckpointError, match="does not fit the network"):
        load_actor(saved)


def edit(saved: Path, **changes) -> None:
    doc = json.loads((saved / POLICY_META).read_text())
    (saved / POLICY_META).write_text(json.dumps({**doc, **changes}))


def test_a_network_that_does_not_fit_the_weights_is_refused(saved: Path) -> None:
    edit(saved, network={"obs_dim": ENV.team_obs_dim, "act_dim": 2, "hidden_sizes": [8, 8]})
    with pytest.raises(CheckpointError, match="does not fit the network"):
        load_actor(saved)
    edit(saved, network={"obs_dim": 0, "act_dim": 2, "hidden_sizes": [8]})
    with pytest.raises(CheckpointError, match="malformed"):
        load_actor(saved)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "other"}, "not an iamappo policy artifact"),
        ({"version": 99}, "format version 99"),
        ({"stage": 3}, "lacks a valid 'stage'"),
        ({"weights_sha256": None}, "lacks a valid 'weights_sha256'"),
    ],
)
def test_bad_fields_are_refused(saved: Path, changes: dict, message: str) -> None:
    edit(saved, **changes)
    with pytest.raises(CheckpointError, match=message):
        load_actor(saved)


def test_truncated_json_is_refused(saved: Path) -> None:
    text = (saved / POLICY_META).read_text()
    (saved / POLICY_META).write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_actor(saved)


def test_meta_is_checked_before_anything_is_written(tmp_path: Path) -> None:
    actor = trained_looking_actor()
    with pytest.raises(ValueError, match="'stage'"):
        save_actor(tmp_path / "a", actor, {"env": {}})
    with pytest.raises(ValueError, match="reserved"):
        save_actor(tmp_path / "a", actor, {**META, "network": {}})
    with pytest.raises(TypeError):
        save_actor(tmp_path / "a", actor, {**META, "config": {"x": object()}})
    assert not (tmp_path / "a").exists()


def test_loading_uses_no_unpickler(saved: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    load_actor(saved)


def test_artifact_id_names_the_weights_and_check_upstream_compares_it(
    saved: Path, tmp_path: Path
) -> None:
    ident = artifact_id(saved)
    assert ident["stage"] == "teacher" and ident["path"] == str(saved.resolve())
    assert (
        ident["weights_sha256"] == json.loads((saved / POLICY_META).read_text())["weights_sha256"]
    )
    moved = saved.rename(tmp_path / "moved")
    check_upstream(ident, artifact_id(moved), "teacher F8")  # a move keeps the identity
    other = save_actor(tmp_path / "other", trained_looking_actor(seed=1), META)
    with pytest.raises(CheckpointError, match=r"teacher F8 given .* is not the one recorded"):
        check_upstream(ident, artifact_id(other), "teacher F8")
