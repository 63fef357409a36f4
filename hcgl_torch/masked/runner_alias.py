"""``MaskedRunner``: the Runner with ``compile`` defaulting to ``"aot"`` (``False``: ``"eager"``)."""

from __future__ import annotations

from hcgl_torch.runner import Runner


class MaskedRunner(Runner):
    def __init__(self, env, graph, gamma=None, seed=0, log_dir=None, log_per_run=False, rounds=False,  # noqa: ANN001, D107
                 compile="aot", slack=0, skip_idle_resets=True) -> None:  # noqa: ANN001
        mode = {False: "eager", True: "dynamo"}.get(compile, compile) if isinstance(compile, bool) else compile
        super().__init__(env, graph, gamma, seed, log_dir, log_per_run, rounds, compile=mode, slack=slack,
                         skip_idle_resets=skip_idle_resets)
