"""Checkpoints: exact round trips, bit-identical resumption, atomic writes, refusal, no pickle."""

import dataclasses
import hashlib
import json
import math
import pickle
from pathlib import Path
from typing import Any

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.torch import load_file, save_file

from iamappo.common.artifact import RECORD
from iamappo.common.checkpoint import (
    check_compatible,
    flatten_state,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    unflatten_state,
)
from iamappo.common.config import ConfigBase
from iamappo.common.errors import CheckpointError, ConfigMismatchError, TrainingError
from iamappo.common.run import Run
from iamappo.common.runlog import read_csv


def assert_same(a: Any, b: Any, where: str = "tree") -> None:
    """Equal structure, types (tuple vs list, bool vs int, int vs float) and values (nan == nan)."""
    assert type(a) is type(b), f"{where}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, torch.Tensor):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=where)
    elif isinstance(a, dict):
        assert list(a) == list(b), f"{where}: keys {list(a)} vs {list(b)}"
        for k in a:
            assert_same(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and math.isnan(a):
        assert math.isnan(b), where
    else:
        assert a == b, f"{where}: {a!r} vs {b!r}"


def json_round_trip(tensors: dict[str, torch.Tensor], skeleton: Any) -> Any:
    return unflatten_state(tensors, json.loads(json.dumps(skeleton)))


def nested_state() -> dict[str, Any]:
    base = torch.arange(12, dtype=torch.float32).reshape(3, 4)
    return {
        "f32": torch.randn(3, 2),
        "f64": torch.tensor([1.5, -math.inf, math.nan], dtype=torch.float64),
        "i64": torch.tensor([[-(2**62), 7]]),
        "u8": torch.randint(0, 256, (5,), dtype=torch.uint8),
        "b": torch.tensor([True, False]),
        "scalar": torch.tensor(3.25),
        "empty": torch.zeros(0, 3),
        "views": {"base": base, "col": base[:, 1], "t": base.t()},
        "ints": {0: torch.ones(2), 7: {"lr": 1e-3}, "name": "x"},
        "tuple": (0.9, 0.999, (None, True)),
        "scalars": [None, True, False, 0, -3, 2**70, 0.1, -0.0, math.inf, -math.inf, math.nan],
        "strings": ["", "a/b", "~0", "ünï"],
        "reserved": {"__tensor__": "not a tensor", "__tuple__": [1], "__dict__": {}},
        "clash": {"a/b": torch.zeros(1), "a": {"b": torch.ones(1)}, "1": 1.0, 1: 2.0},
    }


def test_flatten_unflatten_round_trip_is_exact() -> None:
    state = nested_state()
    tensors, skeleton = flatten_state(state)
    assert len(tensors) == 13 and {"ints/0", "clash/a/b", "clash/a/b#1"} <= tensors.keys()
    assert_same(json_round_trip(tensors, skeleton), state)


def test_a_bare_tensor_and_plain_scalars_round_trip() -> None:
    for tree in (torch.arange(3), 1.5, None, "s", [], {}, ()):
        assert_same(json_round_trip(*flatten_state(tree)), tree)


_DTYPES = [torch.float32, torch.float64, torch.int64, torch.uint8, torch.bool, torch.float16]
_tensors = st.builds(
    lambda seed, dtype, shape: (
        (torch.randn(shape, generator=torch.Generator().manual_seed(seed)) * 100).abs().to(dtype)
    ),
    st.integers(0, 2**31),
    st.sampled_from(_DTYPES),
    st.lists(st.integers(0, 3), max_size=3),
)
_scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5)
_keys = st.integers(-3, 3) | st.text(max_size=4) | st.sampled_from(["__tensor__", "__dict__"])
_trees = st.recursive(
    _scalars | _tensors,
    lambda inner: (
        st.lists(inner, max_size=3)
        | st.lists(inner, max_size=3).map(tuple)
        | st.dictionaries(_keys, inner, max_size=3)
    ),
    max_leaves=12,
)


@settings(max_examples=60, deadline=None)
@given(_trees)
def test_round_trip_of_any_supported_tree(tree: Any) -> None:
    assert_same(json_round_trip(*flatten_state(tree)), tree)


@pytest.mark.parametrize("bad", [object(), {1.5: 0}, {(1, 2): 0}, {True: 0}, [1, {2}]])
def test_unsupported_values_are_refused_with_their_path(bad: Any) -> None:
    with pytest.raises(TypeError, match=r"state\["):
        flatten_state({"x": bad})


def test_unflatten_refuses_mismatched_tensors() -> None:
    tensors, skeleton = flatten_state({"a": torch.zeros(1), "b": torch.ones(1)})
    with pytest.raises(CheckpointError, match="'b'"):
        unflatten_state({"a": tensors["a"]}, skeleton)
    with pytest.raises(CheckpointError, match="extra"):
        unflatten_state({**tensors, "extra": torch.zeros(1)}, skeleton)
    with pytest.raises(CheckpointError, match="malformed"):
        unflatten_state(tensors, {"__tuple__": 3})


# ---- resumption is bit-identical ----
def _make() -> tuple[torch.nn.Module, torch.optim.Optimizer]:
    model = torch.nn.Linear(3, 2)
    return model, torch.optim.Adam(model.parameters(), lr=1e-2, betas=(0.8, 0.99), eps=1e-6)


def _train(model: torch.nn.Module, opt: torch.optim.Optimizer, gen: torch.Generator, n: int):
    for _ in range(n):
        x = torch.randn(8, 3, generator=gen)
        target = torch.randn(8, 2)  # the global RNG
        loss = ((model(x) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_resumed_training_is_bit_identical(tmp_path: Path) -> None:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        model, opt = _make()
        gen = torch.Generator().manual_seed(1)
        _train(model, opt, gen, 3)
        state = {
            "model": model.state_dict(),
            "optim": opt.state_dict(),
            "rng": torch.get_rng_state(),
            "gen": gen.get_state(),
        }
        save_checkpoint(tmp_path, 3, state, {"note": "after 3 updates"})
        _train(model, opt, gen, 4)
        expected = (
            model.state_dict(),
            opt.state_dict(),
            torch.rand(5),
            torch.rand(5, generator=gen),
        )

        torch.manual_seed(123)  # a different init and RNG: everything must come from the file
        model2, opt2 = _make()
        gen2 = torch.Generator()
        loaded, _, step = load_checkpoint(latest_checkpoint(tmp_path))
        model2.load_state_dict(loaded["model"])
        opt2.load_state_dict(loaded["optim"])
        torch.set_rng_state(loaded["rng"])
        gen2.set_state(loaded["gen"])
        _train(model2, opt2, gen2, 4)
        resumed = (
            model2.state_dict(),
            opt2.state_dict(),
            torch.rand(5),
            torch.rand(5, generator=gen2),
        )
    assert step == 3
    assert_same(resumed, expected)


# ---- saving, retention, latest ----
META = {"config": {"lr": 3e-4, "sizes": (64, 64), "inf": math.inf}, "counters": {0: 5}, "x": None}


def test_save_latest_load_round_trip(tmp_path: Path) -> None:
    state = nested_state()
    path = save_checkpoint(tmp_path / "run", 1200, state, META)
    assert path == tmp_path / "run" / "checkpoints" / "step_000000001200"
    assert sorted(p.name for p in path.iterdir()) == ["checkpoint.json", "tensors.safetensors"]
    assert latest_checkpoint(tmp_path / "run") == path
    loaded, meta, step = load_checkpoint(path)
    assert step == 1200
    assert_same(loaded, state)
    assert_same(meta, META)
    assert all(t.device.type == "cpu" for t in load_file(path / "tensors.safetensors").values())
    doc = json.loads((path / "checkpoint.json").read_text())
    assert (
        doc["tensors_sha256"]
        == hashlib.sha256(path.joinpath("tensors.safetensors").read_bytes()).hexdigest()
    )


def test_keep_leaves_only_the_newest(tmp_path: Path) -> None:
    for step in (10, 20, 30, 40):
        save_checkpoint(tmp_path, step, {"w": torch.full((2,), float(step))}, {}, keep=2)
    names = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert names == ["step_000000000030", "step_000000000040"]
    state, _, step = load_checkpoint(latest_checkpoint(tmp_path))
    assert step == 40 and torch.equal(state["w"], torch.full((2,), 40.0))


def test_the_checkpoint_just_saved_is_kept_even_if_older(tmp_path: Path) -> None:
    for step in (10, 20, 5):
        path = save_checkpoint(tmp_path, step, {}, {}, keep=2)
    assert path.is_dir()
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "step_000000000005",
        "step_000000000020",
    ]


def test_saving_a_step_twice_replaces_it(tmp_path: Path) -> None:
    save_checkpoint(tmp_path, 7, {"w": torch.zeros(3)}, {"v": 1})
    path = save_checkpoint(tmp_path, 7, {"w": torch.ones(3)}, {"v": 2})
    state, meta, _ = load_checkpoint(path)
    assert torch.equal(state["w"], torch.ones(3)) and meta == {"v": 2}
    assert [p.name for p in (tmp_path / "checkpoints").iterdir()] == ["step_000000000007"]


def test_latest_ignores_temporaries_and_strays(tmp_path: Path) -> None:
    assert latest_checkpoint(tmp_path) is None
    good = save_checkpoint(tmp_path, 2, {"w": torch.zeros(1)}, {})
    root = tmp_path / "checkpoints"
    crashed = root / ".tmp-step_000000000099-abc"  # a save that died before its rename
    crashed.mkdir()
    (crashed / "tensors.safetensors").write_bytes(b"\x00" * 10)
    (root / "step_000000000500.txt").write_text("not a directory")
    (root / "step_x").mkdir()
    assert latest_checkpoint(tmp_path) == good
    save_checkpoint(tmp_path, 3, {}, {})  # a later save sweeps up the crashed one
    assert not crashed.exists()


def test_a_failed_save_writes_nothing(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match=r"state\['bad'\]"):
        save_checkpoint(tmp_path, 1, {"bad": object()}, {})
    with pytest.raises(TypeError, match="meta"):
        save_checkpoint(tmp_path, 1, {}, {"w": torch.zeros(1)})
    with pytest.raises(ValueError, match="keep"):
        save_checkpoint(tmp_path, 1, {}, {}, keep=0)
    with pytest.raises(ValueError, match="step"):
        save_checkpoint(tmp_path, -1, {}, {})
    assert latest_checkpoint(tmp_path) is None
    assert not (tmp_path / "checkpoints").exists()


# ---- refusal ----
@pytest.fixture
def saved(tmp_path: Path) -> Path:
    return save_checkpoint(tmp_path, 5, {"w": torch.arange(100.0), "k": (1, 2)}, META)


def _rewrite_json(path: Path, **changes: Any) -> None:
    doc = json.loads((path / "checkpoint.json").read_text())
    (path / "checkpoint.json").write_text(json.dumps({**doc, **changes}))


def test_a_flipped_byte_is_refused_as_corrupt(saved: Path) -> None:
    data = bytearray((saved / "tensors.safetensors").read_bytes())
    data[-17] ^= 0x01
    (saved / "tensors.safetensors").write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=r"corrupt.*sha256"):
        load_checkpoint(saved)


@pytest.mark.parametrize("name", ["tensors.safetensors", "checkpoint.json"])
def test_a_missing_file_is_refused(saved: Path, name: str) -> None:
    (saved / name).unlink()
    with pytest.raises(CheckpointError, match=f"{name} is missing"):
        load_checkpoint(saved)


def test_truncated_or_invalid_json_is_refused(saved: Path) -> None:
    text = (saved / "checkpoint.json").read_text()
    (saved / "checkpoint.json").write_text(text[: len(text) // 2])
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(saved)
    (saved / "checkpoint.json").write_bytes(b"\xff\xfe garbage")
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_checkpoint(saved)
    (saved / "checkpoint.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match="not an iamappo checkpoint"):
        load_checkpoint(saved)


def test_unknown_version_and_bad_fields_are_refused(saved: Path) -> None:
    _rewrite_json(saved, version=99)
    with pytest.raises(CheckpointError, match="unknown format version 99"):
        load_checkpoint(saved)
    _rewrite_json(saved, version=1, step="5")
    with pytest.raises(CheckpointError, match="'step'"):
        load_checkpoint(saved)


def test_skeleton_and_tensors_must_match(saved: Path) -> None:
    _rewrite_json(saved, state={"w": {"__tensor__": "v"}, "k": {"__tuple__": [1, 2]}})
    with pytest.raises(CheckpointError, match=r"does not match.*'v'"):
        load_checkpoint(saved)


def test_not_a_directory_is_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="not a checkpoint directory"):
        load_checkpoint(tmp_path / "nowhere")


# ---- no code runs on load ----
class _Exploit:
    """Unpickling this creates the file ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (self.marker, "w"))


@pytest.mark.parametrize("forge_hash", [False, True])
def test_a_pickle_in_place_of_the_tensors_is_refused_unrun(
    saved: Path, tmp_path: Path, forge_hash: bool
) -> None:
    marker = tmp_path / "pwned"
    payload = pickle.dumps(_Exploit(marker))
    pickle.loads(payload).close()  # the payload is live: unpickling it does create the marker
    assert marker.exists()
    marker.unlink()
    (saved / "tensors.safetensors").write_bytes(payload)
    if forge_hash:  # an attacker who also rewrites the JSON gets past the hash, not the parser
        _rewrite_json(saved, tensors_sha256=hashlib.sha256(payload).hexdigest())
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(saved)
    assert not marker.exists()


def test_loading_uses_no_unpickler(saved: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def forbidden(*args: Any, **kwargs: Any) -> None:
        raise AssertionError("load_checkpoint unpickled something")

    for module, name in [
        (pickle, "load"),
        (pickle, "loads"),
        (pickle, "Unpickler"),
        (torch, "load"),
    ]:
        monkeypatch.setattr(module, name, forbidden)
    state, meta, step = load_checkpoint(saved)
    assert step == 5 and state["k"] == (1, 2) and meta == META


def test_an_extra_tensor_in_the_file_is_refused(saved: Path) -> None:
    tensors = load_file(saved / "tensors.safetensors")
    save_file({**tensors, "smuggled": torch.zeros(1)}, saved / "tensors.safetensors")
    digest = hashlib.sha256((saved / "tensors.safetensors").read_bytes()).hexdigest()
    _rewrite_json(saved, tensors_sha256=digest)
    with pytest.raises(CheckpointError, match="smuggled"):
        load_checkpoint(saved)


# ---- compatibility ----
def test_check_compatible_accepts_equal_configs() -> None:
    config = {"lr": 3e-4, "nan": math.nan, "sizes": [64, 64], "env": {"n": 8}}
    check_compatible(config, {**config, "sizes": (64, 64), "env": {"n": 8}})


def test_check_compatible_names_each_difference() -> None:
    saved = {"lr": 3e-4, "env": {"comm_range": 2.0, "n": 8}, "gone": 1, "flag": True}
    current = {"lr": 1e-3, "env": {"comm_range": 3.0, "n": 8}, "new": "x", "flag": 1}
    with pytest.raises(CheckpointError) as info:
        check_compatible(saved, current, what="MAPPO config")
    message = str(info.value)
    assert "MAPPO config" in message
    for line in (
        "lr: saved 0.0003, current 0.001",
        "env.comm_range: saved 2.0, current 3.0",
        "gone: saved 1, current <absent>",
        "new: saved <absent>, current 'x'",
        "flag: saved True, current 1",
    ):
        assert line in message
    assert "env.n" not in message


# ---- the resumable run ----
def _count(
    out: Path, total: int = 5, resume: bool = False, meta: Any = None, fail_at: int = 0
) -> tuple[Run, torch.Tensor]:
    """A toy stage on :class:`Run`: sums the step numbers, checkpointing every 2 steps."""
    run = Run(
        out, meta or {"lr": 1.0}, ["x"], total, resume=resume, progress=False, checkpoint_every=2
    )
    value = torch.zeros(()) if run.restored is None else run.restored["value"]
    with run:
        while not run.finished:
            if run.step + 1 == fail_at:
                raise TrainingError("non-finite toy loss")
            value = value + run.step
            run.advance({"x": float(value)}, state=lambda v=value: {"value": v})
    return run, value


def test_a_run_saves_every_k_steps_and_at_the_end(tmp_path: Path) -> None:
    run, value = _count(tmp_path)
    assert run.step == 5 and float(value) == 0 + 1 + 2 + 3 + 4
    steps = sorted(p.name for p in (tmp_path / "checkpoints").iterdir())
    assert steps == ["step_000000000002", "step_000000000004", "step_000000000005"]
    tree, meta, step = load_checkpoint(latest_checkpoint(tmp_path))
    assert step == 5 and float(tree["value"]) == 10.0
    assert meta == {"run": {"lr": 1.0}, "metrics": {"x": 10.0}}
    assert read_csv(tmp_path / "metrics.csv")["x"] == [0.0, 1.0, 3.0, 6.0, 10.0]
    assert (tmp_path / "tensorboard").is_dir()


def test_a_run_or_an_artifact_is_not_overwritten_without_resume(tmp_path: Path) -> None:
    _count(tmp_path / "run")
    with pytest.raises(TrainingError, match="already holds a run"):
        _count(tmp_path / "run")
    run, value = _count(tmp_path / "run", resume=True)  # nothing left to do
    assert run.step == 5 and float(value) == 10.0
    (tmp_path / "done").mkdir()
    (tmp_path / "done" / RECORD).write_text("{}")  # a finished stage without checkpoints
    with pytest.raises(TrainingError, match="already holds a run"):
        _count(tmp_path / "done")


def test_an_interrupted_run_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    _, whole = _count(tmp_path / "whole")
    with pytest.raises(TrainingError, match=r"toy loss; last good checkpoint: .*step_0+2$"):
        _count(tmp_path / "cut", fail_at=4)
    with pytest.raises(ConfigMismatchError, match=r"lr: saved 1\.0, current 2\.0"):
        _count(tmp_path / "cut", resume=True, meta={"lr": 2.0})
    run, resumed = _count(tmp_path / "cut", resume=True)
    assert run.step == 5 and torch.equal(resumed, whole)
    assert read_csv(tmp_path / "cut" / "metrics.csv") == read_csv(
        tmp_path / "whole" / "metrics.csv"
    )


@dataclasses.dataclass(frozen=True)
class _Grown(ConfigBase):
    """A stage config that gained ``added`` after a run was checkpointed without it."""

    lr: float = 1.0
    added: int = 0


def test_a_config_that_gained_a_field_resumes_at_its_default(tmp_path: Path) -> None:
    _, whole = _count(tmp_path / "whole")
    with pytest.raises(TrainingError):
        _count(tmp_path / "cut", fail_at=4, meta={"config": {"lr": 1.0}})  # written before
    with pytest.raises(ConfigMismatchError, match=r"config\.added: saved 0, current 3"):
        _count(tmp_path / "cut", resume=True, meta={"config": _Grown(added=3)})
    with pytest.raises(ConfigMismatchError, match=r"config\.lr: saved 1\.0, current 2\.0"):
        _count(tmp_path / "cut", resume=True, meta={"config": _Grown(lr=2.0)})
    run, resumed = _count(tmp_path / "cut", resume=True, meta={"config": _Grown()})
    assert run.step == 5 and torch.equal(resumed, whole)
    _, saved, _ = load_checkpoint(latest_checkpoint(tmp_path / "cut"))
    assert saved["run"] == {"config": {"lr": 1.0, "added": 0}}  # saved as its dict
