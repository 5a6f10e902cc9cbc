"""The artifact record: exact round trips; missing, corrupt, tampered and mismatched files
refused; no pickle; every stage's record reads back through the one reader."""

import dataclasses
import hashlib
import json
import pickle
import tempfile
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import save as save_tensors

from iamappo.common.artifact import (
    RECORD,
    WEIGHTS,
    check_upstream,
    read_artifact,
    state_bytes,
    write_artifact,
)
from iamappo.common.errors import CheckpointError
from iamappo.common.lock import LOCK
from iamappo.common.networks import GaussianActor
from iamappo.env import FMAConfig
from iamappo.hierarchy.rules import DivisionPolicy, division_feature_dim
from iamappo.mappo import MAPPOConfig
from iamappo.stages import distill, finetune, imitate, teacher

ENV = FMAConfig()
CONFIG = {"hidden": (8, 4), "lr": 1e-3}


def trained_looking_actor(seed: int = 0) -> GaussianActor:
    """An actor whose every tensor differs from a fresh one's (weights, log std, statistics)."""
    torch.manual_seed(seed)
    actor = GaussianActor(ENV.team_obs_dim, 2, (8, 4), init_log_std=-0.5)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(torch.randn_like(p))
    actor.obs_norm.update(torch.randn(50, ENV.team_obs_dim) * 3 + 1)
    return actor


def save(out: Path, actor: GaussianActor, stage: str = "teacher") -> Path:
    write_artifact(
        out,
        stage=stage,
        kind="actor",
        files={WEIGHTS: state_bytes(actor)},
        config=CONFIG,
        upstream={},
        env=ENV.to_dict(),
        network=actor.spec(),
        info={"note": "made by a test"},
    )
    return out


@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return save(tmp_path / "run", trained_looking_actor())


def test_round_trip_is_exact(saved: Path) -> None:
    original = trained_looking_actor()
    record = read_artifact(saved)
    actor = record.module(GaussianActor)
    want, got = original.state_dict(), actor.state_dict()
    assert want.keys() == got.keys()
    for key in want:
        assert want[key].dtype == got[key].dtype and torch.equal(want[key], got[key]), key
    obs = torch.randn(7, 3, ENV.team_obs_dim) * 4
    with torch.no_grad():
        assert torch.equal(original(obs), actor(obs))
    assert record.config == json.loads(json.dumps(CONFIG))  # tuples come back as lists
    assert record.env == ENV.to_dict() and record.info == {"note": "made by a test"}
    assert actor.spec() == {
        "obs_dim": ENV.team_obs_dim,
        "act_dim": 2,
        "hidden_sizes": [8, 4],
        "inputs": "raw",
        "id_dim": 0,
    }
    assert record.network == actor.spec()


def test_a_division_policy_round_trips_through_its_spec() -> None:
    torch.manual_seed(0)
    pi_f = DivisionPolicy(division_feature_dim(8, 2, "o"), 2, (6, 5), features="o")
    pi_f.obs_norm.update(torch.randn(20, pi_f.in_dim))
    spec = pi_f.spec()
    assert spec == {
        "in_dim": 43,
        "num_formations": 2,
        "hidden_sizes": [6, 5],
        "features": "o",
        "inputs": "raw",
    }
    copy = DivisionPolicy.from_spec(json.loads(json.dumps(spec)), pi_f.state_dict())
    assert all(torch.equal(v, copy.state_dict()[k]) for k, v in pi_f.state_dict().items())
    with pytest.raises(ValueError, match="feature set"):
        DivisionPolicy.from_spec({**spec, "features": "beta"})
    with pytest.raises(ValueError, match="do not fit"):
        DivisionPolicy.from_spec({**spec, "hidden_sizes": [6]}, pi_f.state_dict())


def test_saving_again_replaces_atomically_and_leaves_no_temporaries(saved: Path) -> None:
    other = trained_looking_actor(seed=1)
    save(saved, other)
    assert sorted(p.name for p in saved.iterdir()) == [RECORD, WEIGHTS]
    actor = read_artifact(saved).module(GaussianActor)
    assert torch.equal(actor.log_std, other.log_std)


def test_the_stage_and_kind_are_checked(saved: Path) -> None:
    assert read_artifact(saved, stage="teacher").stage == "teacher"
    assert read_artifact(saved, stage=("distill", "teacher")).stage == "teacher"
    with pytest.raises(
        CheckpointError, match=r"holds a 'teacher' artifact, not one of stage distill"
    ):
        read_artifact(saved, stage="distill")
    assert read_artifact(saved, kind="actor").kind == "actor"
    with pytest.raises(CheckpointError, match="kind 'actor', expected 'division_policy'"):
        read_artifact(saved, kind="division_policy")


@pytest.mark.parametrize("name", [WEIGHTS, RECORD])
def test_a_missing_file_is_refused(saved: Path, name: str) -> None:
    (saved / name).unlink()
    with pytest.raises(CheckpointError, match=rf"{name} is missing.*run the stage again"):
        read_artifact(saved)


def test_a_missing_directory_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="is not a directory"):
        read_artifact(tmp_path / "nowhere", stage="distill")


def test_a_flipped_byte_is_refused_as_corrupt(saved: Path) -> None:
    data = bytearray((saved / WEIGHTS).read_bytes())
    data[-3] ^= 0x01
    (saved / WEIGHTS).write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=rf"{WEIGHTS} is corrupt.*sha256"):
        read_artifact(saved)


def test_weights_of_another_run_are_refused(saved: Path, tmp_path: Path) -> None:
    # a complete artifact of another network, whose weights file is copied over this one's
    other = save(tmp_path / "other", GaussianActor(ENV.team_obs_dim, 2, (5,), 0.0))
    (saved / WEIGHTS).write_bytes((other / WEIGHTS).read_bytes())
    with pytest.raises(CheckpointError, match="corrupt or from another run"):
        read_artifact(saved)
    # ... and with the sha256 edited to match: the shapes do not fit the recorded network
    edit(saved, files=json.loads((other / RECORD).read_text())["files"])
    with pytest.raises(CheckpointError, match="do not fit the network"):
        read_artifact(saved).module(GaussianActor)


def edit(saved: Path, **changes) -> None:
    doc = json.loads((saved / RECORD).read_text())
    (saved / RECORD).write_text(json.dumps({**doc, **changes}))


def test_a_network_that_does_not_fit_the_weights_is_refused(saved: Path) -> None:
    edit(saved, network={"obs_dim": ENV.team_obs_dim, "act_dim": 2, "hidden_sizes": [8, 8]})
    with pytest.raises(CheckpointError, match="do not fit the network"):
        read_artifact(saved).module(GaussianActor)
    edit(saved, network={"obs_dim": 0, "act_dim": 2, "hidden_sizes": [8]})
    with pytest.raises(CheckpointError, match="malformed"):
        read_artifact(saved).module(GaussianActor)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "other"}, "not an iamappo artifact record"),
        ({"version": 99}, "format version 99"),
        ({"stage": 3}, "lacks a valid 'stage'"),
        ({"files": None}, "lacks a valid 'files'"),
        ({"files": {WEIGHTS: 3}}, "'files' must map file names to sha256 strings"),
    ],
)
def test_bad_fields_are_refused(saved: Path, changes: dict, message: str) -> None:
    edit(saved, **changes)
    with pytest.raises(CheckpointError, match=message):
        read_artifact(saved)


def test_truncated_json_is_refused(saved: Path) -> None:
    text = (saved / RECORD).read_text()
    (saved / RECORD).write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match="not valid JSON"):
        read_artifact(saved)


def test_fields_are_checked_before_anything_is_written(tmp_path: Path) -> None:
    files = {WEIGHTS: state_bytes(trained_looking_actor())}
    common = {"stage": "teacher", "config": CONFIG, "upstream": {}}
    with pytest.raises(ValueError, match="kind"):
        write_artifact(tmp_path / "a", kind="policy", files=files, **common)
    with pytest.raises(ValueError, match="the record itself"):
        write_artifact(tmp_path / "a", kind="actor", files={RECORD: b"{}"}, **common)
    with pytest.raises(TypeError):
        bad = {**common, "config": {"x": object()}}
        write_artifact(tmp_path / "a", kind="actor", files=files, **bad)
    assert not (tmp_path / "a").exists()


def test_loading_uses_no_unpickler(saved: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args, **kwargs):
        raise AssertionError("pickle used")

    monkeypatch.setattr(pickle, "Unpickler", refuse)
    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(torch, "load", refuse)
    read_artifact(saved).module(GaussianActor)


def test_the_identity_names_the_files_and_check_upstream_compares_it(
    saved: Path, tmp_path: Path
) -> None:
    ident = read_artifact(saved).identity()
    assert ident["stage"] == "teacher" and ident["kind"] == "actor"
    assert ident["files"] == json.loads((saved / RECORD).read_text())["files"]
    assert str(saved) not in json.dumps(ident)  # no path: a run directory can move
    moved = saved.rename(tmp_path / "moved")
    check_upstream(ident, read_artifact(moved).identity(), "teacher F8")  # a move keeps it
    other = save(tmp_path / "other", trained_looking_actor(seed=1))
    with pytest.raises(CheckpointError, match=r"teacher F8 given is not the one recorded"):
        check_upstream(ident, read_artifact(other).identity(), "teacher F8")


# ---- every stage's record ----
SMALL_ENV = FMAConfig(episode_length=6)
SMALL_MAPPO = MAPPOConfig(
    num_envs=4, rollout_steps=6, total_env_steps=48, update_epochs=1, num_minibatches=2,
    hidden_sizes=(8,),
)  # fmt: skip


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Every training stage once, tiny, each in its reproduce directory."""
    root = tmp_path_factory.mktemp("run")
    dirs = {name: root / name for name in ("teacher8", "teacher4", "distill", "imitate")}
    for c in (8, 4):
        config = teacher.TeacherConfig(formation=c, env=SMALL_ENV, mappo=SMALL_MAPPO)
        teacher.train(config, dirs[f"teacher{c}"], progress=False)
    small = distill.DistillConfig(
        episodes_per_teacher=2, holdout_episodes=1, num_envs=2, capacity=200, epochs=1
    )
    distill.train(small, [dirs["teacher8"], dirs["teacher4"]], dirs["distill"], progress=False)
    il = imitate.ImitateConfig(episodes=2, heldout_episodes=2, epochs=1, hidden_sizes=(8,))
    imitate.train(il, dirs["distill"], dirs["imitate"], progress=False)
    tune = dataclasses.replace(
        finetune.FinetuneConfig().mappo, num_envs=4, rollout_steps=6, total_env_steps=24
    )
    for rule in ("ce", "il"):
        dirs[f"finetune_{rule}"] = root / f"finetune_{rule}"
        under = dirs["imitate"] if rule == "il" else None
        config = finetune.FinetuneConfig(rule=rule, mappo=tune)
        finetune.train(config, dirs["distill"], dirs[f"finetune_{rule}"], under, progress=False)
    return dirs


def test_every_stage_records_its_artifact(pipeline: dict[str, Path]) -> None:
    ids = {name: read_artifact(path).identity() for name, path in pipeline.items()}
    expected = {
        "teacher8": ("teacher", "actor", {}),
        "teacher4": ("teacher", "actor", {}),
        "distill": ("distill", "actor", {k: ids[k] for k in ("teacher8", "teacher4")}),
        "imitate": ("imitate", "division_policy", {"distill": ids["distill"]}),
        "finetune_ce": ("finetune", "actor", {"distill": ids["distill"]}),
        "finetune_il": (
            "finetune",
            "actor",
            {"distill": ids["distill"], "imitate": ids["imitate"]},
        ),
    }
    for name, (stage, kind, upstream) in expected.items():
        record = read_artifact(pipeline[name], stage=stage, kind=kind)
        assert record.upstream == upstream, name
        assert record.env == SMALL_ENV.to_dict(), name
        assert sorted(record.files) == [WEIGHTS], name
        assert sorted(p.name for p in pipeline[name].iterdir()) == [
            LOCK,  # the run directory's lock (common.lock)
            RECORD,
            "checkpoints",
            "metrics.csv",
            "tensorboard",
            WEIGHTS,
        ], name
    assert (
        read_artifact(pipeline["distill"]).config
        == distill.DistillConfig(
            episodes_per_teacher=2, holdout_episodes=1, num_envs=2, capacity=200, epochs=1
        ).to_dict()
    )
    assert "holdout/mse" in read_artifact(pipeline["distill"]).info
    assert "agreement" in read_artifact(pipeline["imitate"]).info
    assert read_artifact(pipeline["finetune_il"]).config["rule"] == "il"
    # every stage's own loader accepts its record, with its upstream checked
    teacher.load(pipeline["teacher8"])
    distill.load(pipeline["distill"], [pipeline["teacher8"], pipeline["teacher4"]])
    imitate.load(pipeline["imitate"], pipeline["distill"])
    finetune.load(pipeline["finetune_il"], pipeline["distill"], pipeline["imitate"], rule="il")
    finetune.load(pipeline["finetune_ce"], pipeline["distill"], rule="ce")


def tampered(pipeline: dict[str, Path], name: str, tmp_path: Path, **changes) -> Path:
    """A copy of stage ``name``'s record and files with record fields changed."""
    out = Path(tempfile.mkdtemp(dir=tmp_path)) / name
    out.mkdir()
    record = read_artifact(pipeline[name])
    for file in record.files:
        (out / file).write_bytes((pipeline[name] / file).read_bytes())
    doc = json.loads((pipeline[name] / RECORD).read_text())
    (out / RECORD).write_text(json.dumps({**doc, **changes}))
    return out


def test_a_tampered_record_is_refused(pipeline: dict[str, Path], tmp_path: Path) -> None:
    # another stage: the loader of the stage it claims to be from refuses the weights' layout,
    # the loader of the stage it is refuses the claim
    relabelled = tampered(pipeline, "distill", tmp_path, stage="teacher")
    with pytest.raises(
        CheckpointError, match="holds a 'teacher' artifact, not one of stage distill"
    ):
        distill.load(relabelled)
    with pytest.raises(CheckpointError, match=r"contradicts itself|not a TeacherConfig"):
        teacher.load(relabelled)
    with pytest.raises(CheckpointError, match="kind 'actor', expected 'division_policy'"):
        imitate.load(tampered(pipeline, "finetune_il", tmp_path, stage="imitate"))
    # a file hash changed: the file no longer matches its record
    files = {WEIGHTS: "0" * 64}
    for name in ("teacher4", "imitate", "finetune_ce"):
        with pytest.raises(CheckpointError, match="corrupt or from another run"):
            read_artifact(tampered(pipeline, name, tmp_path, files=files))
    # an upstream identity changed: the recorded distill run is not the one given
    upstream = read_artifact(pipeline["finetune_il"]).upstream
    forged = {**upstream, "distill": read_artifact(pipeline["teacher8"]).identity()}
    copy = tampered(pipeline, "finetune_il", tmp_path, upstream=forged)
    with pytest.raises(CheckpointError, match=r"distill run .* given is not the one recorded"):
        finetune.load(copy, pipeline["distill"])
    with pytest.raises(CheckpointError, match=r"the distill run .* is not the one recorded"):
        imitate.load(
            tampered(pipeline, "imitate", tmp_path, upstream={"distill": forged["distill"]}),
            pipeline["distill"],
        )


# ---- untrusted records: the declared network is checked before anything is built ----
def built_on(monkeypatch: pytest.MonkeyPatch, cls: type) -> list[str]:
    """The default device of every ``cls.from_spec`` call from now on ("meta": nothing
    allocated; "cpu": a real network)."""
    devices: list[str] = []
    real = cls.from_spec.__func__

    def spy(klass, spec, state=None):
        devices.append(torch.empty(0).device.type)  # the default device now
        return real(klass, spec, state)

    monkeypatch.setattr(cls, "from_spec", classmethod(spy))
    return devices


def safetensors_header(entries: dict) -> bytes:
    """A safetensors file's first bytes: 8-byte little-endian length, then the JSON header."""
    text = json.dumps(entries).encode()
    return len(text).to_bytes(8, "little") + text


def rehash(saved: Path, name: str = WEIGHTS) -> None:
    """Make the record's sha256 of ``name`` match the file again (a forger can do that)."""
    doc = json.loads((saved / RECORD).read_text())
    doc["files"][name] = hashlib.sha256((saved / name).read_bytes()).hexdigest()
    (saved / RECORD).write_text(json.dumps(doc))


HUGE = 10**6


def test_a_record_declaring_a_huge_network_is_refused_without_building_it(
    saved: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    devices = built_on(monkeypatch, GaussianActor)
    edit(saved, network={"obs_dim": HUGE, "act_dim": 2, "hidden_sizes": [HUGE]})
    start = time.perf_counter()
    with pytest.raises(CheckpointError, match=rf"{RECORD}.*1000000.*MAX_DIM"):
        read_artifact(saved).module(GaussianActor)
    assert time.perf_counter() - start < 1.0
    assert "cpu" not in devices  # never built for real (10^12 weights: 4 TB)


def test_weights_declaring_a_huge_tensor_are_refused_from_the_header(
    saved: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the header of a 10^6 x 10^6 network's weights; the file holds no data at all
    spec = {"obs_dim": HUGE, "act_dim": 2, "hidden_sizes": [HUGE]}
    with torch.device("meta"):
        shapes = GaussianActor.from_spec(spec).state_dict()
    devices = built_on(monkeypatch, GaussianActor)
    header = {
        k: {"dtype": "F32", "shape": list(v.shape), "data_offsets": [0, 0]}
        for k, v in shapes.items()
    }
    (saved / WEIGHTS).write_bytes(safetensors_header(header))
    rehash(saved)
    edit(saved, network={"obs_dim": 8, "act_dim": 2, "hidden_sizes": [8]})
    with pytest.raises(CheckpointError, match=rf"{WEIGHTS}.*1000000.*MAX_DIM"):
        read_artifact(saved).module(GaussianActor)
    assert devices == []


@pytest.mark.parametrize(
    "length, says",
    [
        (1 << 40, "header of 1099511627776 bytes"),  # larger than the file and the cap
        (3, "not valid JSON"),
    ],
)
def test_a_weights_file_with_a_bad_header_is_refused(saved: Path, length: int, says: str) -> None:
    (saved / WEIGHTS).write_bytes(length.to_bytes(8, "little") + b"[1, 2, 3]")
    rehash(saved)
    with pytest.raises(CheckpointError, match=says):
        read_artifact(saved).module(GaussianActor)


@pytest.mark.parametrize(
    "network, says",
    [
        ({"obs_dim": ENV.team_obs_dim, "act_dim": 2, "hidden_sizes": [8, 8]}, r"\[8, 8\]"),
        ({"obs_dim": ENV.team_obs_dim, "act_dim": 3, "hidden_sizes": [8, 4]}, "log_std"),
        ({"obs_dim": ENV.team_obs_dim, "act_dim": 2, "hidden_sizes": [8]}, "mean.net.4"),
        ({"obs_dim": ENV.team_obs_dim, "act_dim": 2, "hidden_sizes": [8, 4, 4]}, "mean.net.6"),
    ],
)
def test_a_spec_that_lies_about_the_weights_is_refused_before_building(
    saved: Path, monkeypatch: pytest.MonkeyPatch, network: dict, says: str
) -> None:
    devices = built_on(monkeypatch, GaussianActor)
    edit(saved, network=network)
    with pytest.raises(CheckpointError, match=rf"{RECORD}.*do not fit the network.*{says}"):
        read_artifact(saved).module(GaussianActor)
    assert devices == ["meta"]  # the shapes it implies were compared, nothing was built


def test_weights_of_another_dtype_are_refused(saved: Path) -> None:
    actor = trained_looking_actor()
    state = {k: v.double() for k, v in actor.state_dict().items()}  # float64 weights
    (saved / WEIGHTS).write_bytes(save_tensors(state))
    rehash(saved)
    with pytest.raises(CheckpointError, match=r"mean.net.0.weight: F64 \[8, 34\], expected F32"):
        read_artifact(saved).module(GaussianActor)


def test_a_division_policy_spec_is_checked_against_its_weights(tmp_path: Path) -> None:
    pi_f = DivisionPolicy(division_feature_dim(8, 2, "o"), 2, (6,), features="o")
    out = tmp_path / "imitate"
    write_artifact(
        out,
        stage="imitate",
        kind="division_policy",
        files={WEIGHTS: state_bytes(pi_f)},
        config={},
        upstream={},
        network=pi_f.spec(),
    )
    assert read_artifact(out).module(DivisionPolicy).spec() == pi_f.spec()
    edit(out, network={**pi_f.spec(), "hidden_sizes": [HUGE, HUGE]})
    with pytest.raises(CheckpointError, match="MAX_DIM"):
        read_artifact(out).module(DivisionPolicy)
    edit(out, network={**pi_f.spec(), "num_formations": 3})
    with pytest.raises(CheckpointError, match="do not fit the network"):
        read_artifact(out).module(DivisionPolicy)


def test_the_limits_admit_every_network_the_package_trains() -> None:
    from iamappo.common.artifact import MAX_DIM, MAX_LAYERS, MAX_PARAMS

    assert MAX_DIM >= 1024 and MAX_LAYERS >= 8 and MAX_PARAMS >= 10**7
    with torch.device("meta"):  # far past any preset
        big = GaussianActor(1024, 2, [1024] * 8, init_log_std=0.0)
    assert sum(p.numel() for p in big.state_dict().values()) < MAX_PARAMS


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"kind": "policy"}, "kind 'policy' is not one of"),
        ({"upstream": {"distill": []}}, "upstream 'distill'"),
        ({"upstream": {"distill": {"stage": "distill", "kind": "actor"}}}, "upstream 'distill'"),
        ({"upstream": {"d": {"stage": "distill", "kind": "actor", "files": {"w": 3}}}}, "'d'"),
    ],
)
def test_a_record_with_a_bad_kind_or_upstream_is_refused(
    saved: Path, changes: dict, message: str
) -> None:
    edit(saved, **changes)
    with pytest.raises(CheckpointError, match=message):
        read_artifact(saved)


def test_a_changed_kind_is_refused_by_the_loader(saved: Path) -> None:
    edit(saved, kind="division_policy")
    with pytest.raises(CheckpointError, match="kind 'division_policy', expected 'actor'"):
        teacher.load(saved)
