"""The resumable run every training stage uses: refuse or resume, log, progress, save every k.

A stage builds its learner, then::

    run = Run(out_dir, meta, columns, total=epochs, ...)
    if run.restored is not None:          # resuming: the saved tree of the newest checkpoint
        learner.load(run.restored)
    with run:
        while not run.finished:
            metrics = ...one iteration or epoch...
            run.advance(metrics, state=learner.tree)   # log, progress, save when due

``meta`` describes everything the run's result depends on (configs, upstream identities,
digests of collected data): JSON-able values, or config objects (saved as their dicts).
Resuming compares it with the checkpoint's and refuses, with a
:class:`~iamappo.common.errors.ConfigMismatchError` listing every difference, when they differ.
A config object is compared as the checkpoint's config read back by its own class, so a field
added to the class since the checkpoint was written counts as its default. A directory that
already holds a run or a finished artifact is refused unless ``resume``; a finished artifact
without a checkpoint is refused even then (a resume would start from scratch and replace it).

A run takes the directory's lock (:mod:`iamappo.common.lock`) before it looks at what is there,
and keeps it until the process exits, so the stage can still write its artifact after the run;
another process that wants to write the directory meanwhile is refused with a LockError.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import torch
from tqdm import tqdm

from iamappo.common.artifact import RECORD
from iamappo.common.checkpoint import (
    check_compatible,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from iamappo.common.config import ConfigBase
from iamappo.common.errors import ConfigError, TrainingError
from iamappo.common.lock import hold
from iamappo.common.runlog import RunLog

log = logging.getLogger(__name__)


class Run:
    """One resumable run of ``total`` steps (iterations or epochs) in ``out_dir``.

    Attributes:
        step: steps done so far (the checkpoint's step when resuming, else 0).
        restored: the state tree saved with that checkpoint, or None for a fresh run.
    """

    def __init__(
        self,
        out_dir: str | Path,
        meta: Mapping[str, Any],
        columns: Sequence[str],
        total: int,
        *,
        resume: bool = False,
        progress: bool = True,
        desc: str = "train",
        unit: str = "it",
        checkpoint_every: int = 10,
        keep_checkpoints: int = 3,
    ) -> None:
        self.out = Path(out_dir)
        self.meta = {k: v.to_dict() if isinstance(v, ConfigBase) else v for k, v in meta.items()}
        self._schemas = {k: type(v) for k, v in meta.items() if isinstance(v, ConfigBase)}
        self.total = total
        self.every, self.keep = checkpoint_every, keep_checkpoints
        checkpoint = self.check_start(self.out, resume)
        if resume and checkpoint is None:
            log.info("no checkpoint in %s: starting from scratch", self.out)
        self.step = 0
        self.restored: Any = None
        self.last_saved = checkpoint
        if checkpoint is not None:
            tree, saved, self.step = load_checkpoint(checkpoint)
            check_compatible(self._read_back(saved["run"]), self.meta, what="run configuration")
            self.restored = tree
        self._columns, self._progress, self._desc, self._unit = columns, progress, desc, unit

    def _read_back(self, saved: dict[str, Any]) -> dict[str, Any]:
        """``saved`` with each config of :attr:`meta` read back by its class (defaults filled);
        one its class refuses is left as saved, to be listed as a difference."""
        out = dict(saved)
        for key, schema in self._schemas.items():
            if isinstance(out.get(key), dict):
                with contextlib.suppress(ConfigError):
                    out[key] = schema.from_dict(out[key]).to_dict()
        return out

    @staticmethod
    def check_start(out_dir: str | Path, resume: bool) -> Path | None:
        """Take the lock of ``out_dir`` (LockError if another process holds it), refuse a
        directory that holds a run or a finished artifact unless ``resume``, and a finished
        artifact without a checkpoint even then; return its newest checkpoint. Stages call it
        before collecting data, so a refusal costs nothing."""
        out = Path(out_dir)
        hold(out)
        checkpoint = latest_checkpoint(out)
        finished = (out / RECORD).exists()
        if not resume and (checkpoint is not None or finished):
            raise TrainingError(
                f"{out_dir} already holds a run: pass --resume (resume=True) to continue it, "
                "or choose a new directory"
            )
        if finished and checkpoint is None:
            raise TrainingError(
                f"{out_dir} holds a finished {_stage_of(out)} ({RECORD}) and no checkpoint to "
                "resume from: resuming would start again and replace it; delete it or choose "
                "another directory"
            )
        remove_leftovers(out)
        return checkpoint

    @property
    def finished(self) -> bool:
        return self.step >= self.total

    def __enter__(self) -> Run:
        self.runlog = RunLog(self.out, self._columns, resume_step=self.step or None)
        self.bar = tqdm(
            total=self.total,
            initial=self.step,
            disable=not self._progress,
            desc=self._desc,
            unit=self._unit,
        )
        return self

    def advance(
        self,
        metrics: Mapping[str, float],
        state: Callable[[], Any],
        postfix: Mapping[str, str] | None = None,
    ) -> None:
        """One step done: log ``metrics``, move the bar, and save ``state()`` when due (every
        ``checkpoint_every`` steps and at the last)."""
        self.step += 1
        self.runlog.log(self.step, metrics)
        self.bar.update(1)
        if postfix:
            self.bar.set_postfix(postfix)
        if self.step % self.every == 0 or self.step == self.total:
            self.runlog.sync()  # every row up to the checkpoint is on disk before it
            meta = {"run": self.meta, "metrics": dict(metrics)}
            self.last_saved = save_checkpoint(self.out, self.step, state(), meta, keep=self.keep)

    def __exit__(
        self,
        kind: type[BaseException] | None,
        err: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.bar.close()
        self.runlog.close()
        if isinstance(err, TrainingError):
            raise TrainingError(
                f"{err}; last good checkpoint: {self.last_saved or 'none'}"
            ) from err


def _stage_of(out: Path) -> str:
    """The stage a record names (for messages; 'stage' if it names none)."""
    try:
        stage = json.loads((out / RECORD).read_text(encoding="utf-8")).get("stage")
    except (OSError, ValueError, AttributeError):
        stage = None
    return stage if isinstance(stage, str) and stage.isidentifier() else "stage"


def remove_leftovers(directory: str | Path) -> None:
    """Delete what writes killed halfway left in ``directory``: the temporary siblings
    (``.NAME.tmp-HEX``) of :func:`~iamappo.common.files.write_atomic`. Only for a directory whose
    lock this process holds, so no write of another process is in flight there."""
    for entry in Path(directory).glob(".*.tmp-*"):
        if entry.is_file():
            entry.unlink(missing_ok=True)


Stateful = Any
"""A module or optimizer (``state_dict`` / ``load_state_dict``) or a ``torch.Generator``
(``get_state`` / ``set_state``)."""


def snapshot(parts: Mapping[str, Stateful]) -> dict[str, Any]:
    """The checkpoint tree of named parts: each one's state dict, or a generator's state."""
    return {
        name: part.get_state() if isinstance(part, torch.Generator) else part.state_dict()
        for name, part in parts.items()
    }


def restore(tree: Mapping[str, Any], parts: Mapping[str, Stateful]) -> None:
    """Load a :func:`snapshot` tree back into the same named parts."""
    for name, part in parts.items():
        if isinstance(part, torch.Generator):
            part.set_state(tree[name])
        else:
            part.load_state_dict(tree[name])
