"""Jitted programs shared by an explicit key.

`jax.jit` keeps its compilations on the jitted function object; a second object (a second
Trainer, Forecaster or parity check of the same model) compiles again. `Programs` maps a key
that spells out everything a program depends on to the one jitted function built for it, so
that callers with equal keys share the function and its compilations:

- ("train_step", model graph, cfg, steps_per_epoch, mesh): pmjax.train.Trainer;
- ("eval_clip", model graph, mesh): pmjax.train.evaluate / run_clip;
- ("forecast", model graph): pmjax.model.Forecaster (first frame, frame with memory);
- ("optimizer_update", model graph, cfg): parity's optimizer step.

A model graph (`nnx.graphdef(model)`) compares by value: equal configs build equal graphs. An
optimizer's graph is not in a key: it holds the optax transformation, whose functions compare
by identity; a program keyed on (model graph, cfg, steps_per_epoch) is built from the first
caller's optimizer and serves every optimizer `pmjax.optim.make_optimizer` builds from the same
values (the same transformation, state layout and schedule).

A table holds at most `maxsize` programs (the oldest built is dropped first; a dropped program
compiles again when its key comes back). `PROGRAMS` is the process's default table (what the
CLI, the tests and parity share); a caller that wants programs of its own passes a fresh
`Programs()` (pmjax.train.Trainer's `programs`), and `clear()` drops every entry.
"""

from __future__ import annotations

from typing import Callable, Hashable

__all__ = ["Programs", "PROGRAMS"]


class Programs:
    """key -> program, each built once by `get(key, build)`; at most `maxsize` kept."""

    def __init__(self, maxsize: int = 32):
        self.maxsize = maxsize
        self._built: dict[Hashable, object] = {}

    def get(self, key: Hashable, build: Callable[[], object]):
        """The program of `key`, calling `build()` the first time the key is asked for."""
        if key not in self._built:
            if len(self._built) >= self.maxsize:
                self._built.pop(next(iter(self._built)))
            self._built[key] = build()
        return self._built[key]

    def clear(self) -> None:
        self._built.clear()

    def __len__(self) -> int:
        return len(self._built)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._built


PROGRAMS = Programs()
