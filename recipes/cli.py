"""The recipes' command line, without torch: parsing, validation, ``--resume`` and the results.

Nothing here imports torch, tensordict or the toolkit, so a recipe that builds its parser
from this module before its own heavy imports answers ``--help`` and refuses bad options
in a fraction of a second. Errors are one line naming the option, exit code 2, before any
folder is made (``OneLineErrors``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from pathlib import Path

from cli_defaults import MASKED_MIN_RUNS, RUNS_PER_WORKER, auto_async_epochs, auto_engine, auto_threads, auto_workers
from cli_results import print_results, results_lines  # noqa: F401  (re-exported for the recipes)

# recipes run as scripts from anywhere: make the repository importable
ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

# options that cannot change a run's numbers: a resumed run may use other values (another
# machine, another terminal); every other option must agree with the folder's saved one
NEUTRAL = {"threads", "no_progress", "workers", "out", "resume", "epochs", "backend", "ray_address"}
# the masked engine's options do nothing with --engine runner; --compile is compared: a compiled
# env step rounds float32 differently (Segway's J differs in the 7th digit)
NEUTRAL_WITH_RUNNER = {"masked_compile", "masked_reset_pass"}


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1."""
    value = _int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def nonnegative_int(text: str) -> int:
    """An argparse type: an integer >= 0."""
    value = _int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Description and epilog as written; every option's default after its help (except
    ``None``: an option whose default is spelled out in its help)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if default is not None and default is not argparse.SUPPRESS and default is not False \
                and "%(default)" not in text and action.option_strings:
            text += " (default: %(default)s)"
        return text


class OneLineErrors(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line on stderr (no usage block), exit code 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def cli_parser(doc: str, examples: str, **kwargs) -> OneLineErrors:
    """A one-line-error parser: ``doc``'s first paragraph as description, ``examples`` as epilog."""
    return OneLineErrors(description=short_description(doc), epilog=examples, formatter_class=HelpFormatter,
                         allow_abbrev=False, **kwargs)


def short_description(doc: str) -> str:
    """A module docstring's text up to its first blank line after the first paragraph
    (the example command lines go to the epilog)."""
    paragraphs = [p.strip() for p in (doc or "").strip().split("\n\n")]
    prose = [p for p in paragraphs if p and not p.lstrip().startswith(("python ", ".venv/"))]
    return "\n\n".join(prose[:2])


class RecipeParser(OneLineErrors):
    """The parser of an experiment recipe.

    Its ``--envs`` default may depend on ``--setting``; its setting-specific switches are
    refused (not silently ignored) where they do not apply; its ``--setting`` may name several
    settings (``A,B`` or ``all``; ``args.settings`` lists them, ``common.run_in_workers`` runs
    them). ``--resume FOLDER`` takes every option not given from the folder's
    ``config.json`` and refuses given ones that differ from it (:data:`NEUTRAL` aside). Every
    combination is checked here, before any folder is made."""

    envs_by_setting: dict[str, int] | None = None
    settings: list[str] = []
    experiment: str = ""
    #: ``--async-epochs auto`` on the masked engine (``cli_defaults.auto_async_epochs``); or a
    #: function of the setting's arguments giving it
    fast_async_epochs: int | Callable[[argparse.Namespace], int] = 0
    #: the same on the Runner, where a setting's cycle costs about the same however many of its
    #: runs are live (per-cycle overhead), so that runs not waiting for the slowest saves time
    runner_async_epochs: int | Callable[[argparse.Namespace], int] = 0

    def __init__(self, *args, **kwargs) -> None:
        # no abbreviations: run_in_workers rewrites options by their full names
        super().__init__(*args, allow_abbrev=False, **kwargs)
        self.scopes: dict[str, tuple[Callable[[argparse.Namespace], bool], str]] = {}
        self.masked_refusal: Callable[[argparse.Namespace], str | None] | None = None
        self.masked_slower: Callable[[argparse.Namespace], str | None] | None = None

    def scope(self, dest: str, applies: Callable[[argparse.Namespace], bool], where: str) -> None:
        """Refuse a non-default value of option ``dest`` when ``applies(args)`` is False;
        ``where`` names what it applies to, for the error message. With several settings,
        the value must apply to one of them, and only those get it."""
        self.scopes[dest] = (applies, where)

    def masked_support(self, refusal: Callable[[argparse.Namespace], str | None], *,
                       slower: Callable[[argparse.Namespace], str | None] | None = None) -> None:
        """Say which settings the masked engine runs: ``refusal(args)`` (per setting) names
        what it cannot run, or ``None``. ``--engine masked`` is refused there before any folder
        or shard exists (the engine's own check comes only once the graph is built, inside
        each shard), and ``--engine auto`` picks the masked engine elsewhere
        (``cli_defaults.auto_engine``; a recipe that never calls this runs on the Runner),
        except where ``slower(args)`` names why the masked engine, though it runs the setting,
        is the slower one there (``--engine masked`` still runs it)."""
        self.masked_refusal, self.masked_slower = refusal, slower

    def resolved(self, ns: argparse.Namespace, setting: str) -> tuple[str, int]:
        """The engine and ``--async-epochs`` that ``auto`` gives ``setting``."""
        one = self.for_setting(ns, setting)
        engine = auto_engine(one, self.masked_refusal, self.masked_slower)
        def per_setting(k: int | Callable[[argparse.Namespace], int]) -> int:
            return k(one) if callable(k) else k
        return engine, auto_async_epochs(one, engine, per_setting(self.fast_async_epochs),
                                         per_setting(self.runner_async_epochs))

    def parse_args(self, args=None, namespace=None):  # type: ignore[override]
        unset = object()
        dests = [a.dest for a in self._actions if a.dest != "help"]
        ns = super().parse_args(args, argparse.Namespace(**{d: unset for d in dests}))
        given = {d for d in dests if getattr(ns, d) is not unset}
        for d in dests:
            if d not in given:
                setattr(ns, d, self.get_default(d))
        ns.finished = False
        if ns.resume is not None:
            self._take_saved_options(ns, given)
        names = self.all_settings if ns.setting == "all" else [s for s in ns.setting.split(",") if s]
        unknown = [s for s in names if s not in self.settings]
        if unknown or not names or len(set(names)) != len(names):
            self.error(f"--setting {ns.setting}: expected one of {', '.join(self.settings)}, several of them "
                       "separated by commas (each once), or all")
        ns.settings = names
        ns.workers, ns.threads = auto_workers(ns), auto_threads(ns)
        if len(names) == 1:
            ns.setting = names[0]
            if ns.envs is None:
                ns.envs = self.envs_by_setting[ns.setting]
            ns.engine, ns.async_epochs = self.resolved(ns, ns.setting)  # several: each shard's, by run_in_workers
        for dest, (applies, where) in self.scopes.items():
            value = getattr(ns, dest)
            if value != self.get_default(dest) and not any(applies(self.for_setting(ns, s)) for s in names):
                self.error(f"--{dest.replace('_', '-')} {value} applies only to {where}, "
                           f"so with --setting {ns.setting} it would have no effect")
        self._check_combinations(ns)
        if ns.finished:
            print(f"{ns.resume} has finished its {ns.epochs} epochs; nothing to do (a larger --epochs extends it)")
            print_results([Path(ns.resume)])
            self.exit(0)
        return ns

    # ------------------------------------------------------------------ checks
    def _check_combinations(self, ns: argparse.Namespace) -> None:
        several = len(ns.settings) > 1
        if ns.engine == "masked" and self.masked_refusal is not None:
            for setting in ns.settings:
                reason = self.masked_refusal(self.for_setting(ns, setting))
                if reason:
                    self.error(f"--engine masked cannot run --setting {setting}: {reason}; use --engine runner")
        if ns.resume is not None and (ns.workers > 1 or several or ns.backend != "local"):
            self.error("--resume continues one run folder in one process: without --workers, several settings or "
                       "--backend ray (resume each shard folder on its own, then merge them with "
                       "recipes/merge_runs.py)")
        if ns.ray_address is not None and ns.backend != "ray":
            self.error(f"--ray-address {ns.ray_address} applies only to --backend ray")
        if ns.workers > ns.runs:
            self.error(f"--workers {ns.workers} is more than --runs {ns.runs}: each worker needs a run")
        if ns.async_epochs and ns.evaluation == "deterministic":
            self.error("--async-epochs needs --evaluation stochastic: with async epochs some runs evaluate while "
                       "others learn, and the agents' deterministic flag is shared by all runs")
        if ns.resume is None:
            out = Path(ns.out)
            blocking = next((p for p in [out, *out.parents] if p.exists()), None)
            if blocking is not None and not blocking.is_dir():
                self.error(f"--out {ns.out}: {blocking} is a file, not a folder")
            if blocking is not None and not os.access(blocking, os.W_OK):
                self.error(f"--out {ns.out}: {blocking} is not writable")

    def _take_saved_options(self, ns: argparse.Namespace, given: set[str]) -> None:
        """``--resume``: check the folder, fill in the options not ``given`` from its saved
        configuration, refuse given ones that differ; ``ns.finished`` where there is nothing
        left to run."""
        folder = Path(ns.resume)
        if not folder.exists():
            self.error(f"--resume {folder}: no such folder")
        if not folder.is_dir():
            self.error(f"--resume {folder}: not a folder")
        if not (folder / "config.json").is_file():
            self.error(f"--resume {folder}: not a run folder (it has no config.json)")
        try:
            saved = json.loads((folder / "config.json").read_text())
        except (OSError, ValueError) as e:
            self.error(f"--resume {folder}: its config.json cannot be read ({e})")
        if saved.get("shards"):
            self.error(f"--resume {folder}: a merged folder; resume its shard folders (in its config.json) and "
                       "merge them again")
        if self.experiment and saved.get("experiment") != self.experiment:
            self.error(f"--resume {folder}: a run of {saved.get('experiment')!r}, not of this recipe "
                       f"({self.experiment!r})")
        options = self.saved_options(saved)
        done = last_epoch(folder)
        if done is not None:  # a folder extended before: it has more epochs than it was started with
            options["epochs"] = max(int(options.get("epochs", done)), done)
        differ = []
        for dest, value in options.items():
            if dest not in ns or (dest in NEUTRAL and dest != "epochs"):  # these take this command's values
                continue
            if dest not in given:
                setattr(ns, dest, value)
            elif dest != "epochs" and getattr(ns, dest) != value and not (
                    dest in NEUTRAL_WITH_RUNNER and options.get("engine", "runner") == "runner"):
                differ.append(f"--{dest.replace('_', '-')} (saved {_show(value)}, given {_show(getattr(ns, dest))})")
        if differ:
            self.error(f"--resume {folder}: options differ from the saved run: {', '.join(differ)}; leave them out "
                       "to continue it as it was")
        if done is not None and ns.epochs < done:
            self.error(f"--epochs {ns.epochs}: {folder} has {done} epochs already")
        ns.finished = (folder / "DONE").exists() and done is not None and ns.epochs <= done

    def saved_options(self, saved: dict) -> dict:
        """The options of a saved ``config.json``, by parser ``dest``: its ``args`` (the parsed
        command line), or for folders written before those were saved, its fields and
        ``options`` (the setting without the suffix that deep agents add)."""
        if "args" in saved:
            return dict(saved["args"])
        dests = {a.dest for a in self._actions}
        out = {k: v for k, v in {**saved, **saved.get("options", {})}.items() if k in dests}
        setting = saved.get("setting", "")
        if setting not in self.settings:  # e.g. H_GPOMDP_PGPE_gpomdp_sb3-sac
            out["setting"] = max((s for s in self.settings if setting.startswith(s + "_")), key=len, default=setting)
        return out

    # ------------------------------------------------------------------ settings
    def for_setting(self, ns: argparse.Namespace, setting: str) -> argparse.Namespace:
        """A copy of the parsed ``ns`` for one of its settings."""
        return argparse.Namespace(**{**vars(ns), "setting": setting, "settings": [setting]})

    def without_options_not_for(self, argv: list[str], ns: argparse.Namespace, setting: str) -> list[str]:
        """``argv`` without the scoped switches set in ``ns`` that do not apply to ``setting``."""
        one = self.for_setting(ns, setting)
        for action in self._actions:
            scoped = self.scopes.get(action.dest)
            if scoped and getattr(ns, action.dest) != self.get_default(action.dest) and not scoped[0](one):
                for name in action.option_strings:
                    argv = without_option(argv, name, takes_value=action.nargs != 0)
        return argv


def _show(value) -> str:
    return repr(value) if isinstance(value, str) else str(value)


def saved_args(args: argparse.Namespace) -> dict:
    """What ``config.json`` keeps of the parsed command line (``--resume`` reads it back)."""
    return {k: v for k, v in vars(args).items() if k not in ("resume", "settings", "finished")}


def last_epoch(folder: Path) -> int | None:
    """The last epoch a run folder has evaluated (its ``summary.json``), if any."""
    try:
        epochs = json.loads((Path(folder) / "summary.json").read_text())["epochs"]
    except (OSError, ValueError, KeyError):
        return None
    return int(epochs[-1]) if epochs else None


def without_option(argv: list[str], name: str, takes_value: bool = True) -> list[str]:
    """``argv`` without ``name VALUE`` / ``name=VALUE`` (``name`` alone if not ``takes_value``)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == name:
            skip = takes_value
        elif not a.startswith(name + "="):
            out.append(a)
    return out


EPILOG = """\
examples:
  # the paper's experiment: {runs} runs of the default setting, on this machine's cores
  python {script}
  # a quick look: 4 runs, 2 short epochs
  python {script} --setting {setting} --runs 4 --epochs 2 --episodes 20 --eval-episodes 5
  # every setting, their processes sharing this machine's cores
  python {script} --setting all
  # the strictly sequential protocol: one process, the event-driven Runner, every run in step
  python {script} --engine runner --async-epochs 0 --workers 1
  # continue an interrupted run (its options are read from the folder)
  python {script} --resume runs/{experiment}_{setting}_YYYYmmdd-HHMMSS
  # extend a finished run to 50 epochs
  python {script} --resume runs/{experiment}_{setting}_YYYYmmdd-HHMMSS --epochs 50

Without --engine, --async-epochs, --workers and --threads a recipe runs its fast configuration
(recipes/cli_defaults.py): the masked engine where the graph runs on it, compiled, with 10 runs
or more; one worker process per core.

Each run writes a folder under --out: config.json, metrics.csv, summary.json, J.png, L.png,
graph diagram, TensorBoard events, checkpoint.pt. At the end the recipe prints the folder,
the final J and L, and the TensorBoard command that shows them."""


def base_parser(description: str, settings: list[str], epochs: int, episodes: int, eval_episodes: int,
                default_setting: str, envs: int | dict[str, int] = 1, rounds: bool = True,
                masked_reset_pass: str = "when-needed", experiment: str = "", script: str = "",
                async_epochs: int = 0) -> RecipeParser:
    """The CLI every recipe shares; defaults reproduce the paper (``envs``/``rounds``: the
    recipe's default E, one for all settings or per setting, and learning rounds; see
    ``docs/results.md`` for why; ``masked_reset_pass``: the masked engine's default, by how
    often the recipe's episodes start; ``experiment``: the name of its run folders, which
    ``--resume`` checks; ``script``: its path, for the examples; ``async_epochs``: the K of
    ``--async-epochs`` auto on the masked engine). With no engine, worker or thread option the
    recipe runs its fast configuration (``cli_defaults``)."""
    script = script or f"recipes/{Path(sys.argv[0]).name}"
    epilog = EPILOG.format(script=script, setting=default_setting, experiment=experiment or "NAME", runs=100)
    p = RecipeParser(prog=Path(script).name, description=short_description(description), epilog=epilog,
                     formatter_class=HelpFormatter)
    p.settings = list(settings)
    p.all_settings = list(settings)  # what --setting all runs (a recipe may leave some out)
    p.experiment = experiment
    p.add_argument("--setting", default=default_setting, metavar="SETTING",
                   help=f"which agent/graph to run: {', '.join(settings)}; several separated by commas, or all "
                        "(each its own experiment and run folder, their processes scheduled on --workers)")
    p.add_argument("--runs", type=positive_int, default=100, help="independent runs R, batched in one process")
    envs_help = "parallel environments E per run (1: the original's sequential protocol)"
    if isinstance(envs, dict):
        p.envs_by_setting = dict(envs)
        envs_help += "; default per setting: " + ", ".join(f"{k} {v}" for k, v in envs.items())
        envs = None
    p.add_argument("--envs", type=positive_int, default=envs, help=envs_help)
    p.add_argument("--rounds", action=argparse.BooleanOptionalAction, default=rounds,
                   help="with E > 1: learn in synchronous rounds of one episode per element (see Runner)")
    p.add_argument("--epochs", type=nonnegative_int, default=epochs,
                   help="learning epochs, each followed by an evaluation; epoch 0 is the evaluation before "
                        "learning (0: only that)")
    p.add_argument("--episodes", type=positive_int, default=episodes, help="learning episodes per epoch and run")
    p.add_argument("--eval-episodes", type=positive_int, default=eval_episodes, help="evaluation episodes per run")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="run r uses seed + r")
    p.add_argument("--out", default=str(ROOT / "runs"), help="folder receiving the run folder")
    p.add_argument("--resume", default=None, metavar="FOLDER",
                   help="continue the run in FOLDER with its saved options (given ones must agree, apart from "
                        "--epochs to extend it, --threads and --no-progress)")
    p.add_argument("--evaluation", choices=["stochastic", "deterministic"], default="stochastic",
                   help="evaluation policy: the paper's (stochastic) or the mean")
    p.fast_async_epochs = async_epochs
    p.add_argument("--async-epochs", type=nonnegative_int, default=None, metavar="K",
                   help="let every run go through K epochs on its own between checkpoints (fewer cycles: "
                        "no run waits for the slowest; checkpoints every K epochs; the same numbers); 0: all "
                        f"runs in step (default: {async_epochs} on the masked engine with stochastic evaluation, "
                        "else 0)")
    p.add_argument("--engine", choices=["auto", "runner", "masked"], default="auto",
                   help="runner: the event-driven Runner; masked: the whole cycle as one compiled, sync-free "
                        "function (hcgl_torch.engine; GPOMDP/PGPE/RWR/REPS graphs); auto: masked where the "
                        f"setting's graph runs on it, compiled, with --runs {MASKED_MIN_RUNS} or more, else runner")
    p.add_argument("--masked-compile", choices=["aot", "dynamo"], default="aot",
                   help="--engine masked: compile the cycle ahead of time with AOTInductor (faster per cycle; "
                        "packages cached in ~/.cache/hcgl_torch/aot) or with torch.compile")
    p.add_argument("--masked-reset-pass", choices=["when-needed", "every-cycle"], default=masked_reset_pass,
                   help="--engine masked: the reset pass only on cycles where an element starts an episode "
                        "(torch.cond: for long episodes) or on every cycle, masked (for episodes that start on "
                        "most cycles: no cond, and the state is computed in place); the same numbers")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="torch threads, split between the --workers (default: this machine's cores)")
    p.add_argument("--compile", action=argparse.BooleanOptionalAction, default=True,
                   help="torch.compile the env step with --engine runner, and the masked cycle with --engine "
                        "masked (falls back to eager where compiling fails)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bars")
    p.add_argument("--workers", type=positive_int, default=None,
                   help="processes sharing the runs (contiguous seeds, --threads split between them), merged "
                        "into one run folder as recipes/merge_runs.py does: how one experiment uses several cores "
                        f"(default: one per core with at least {RUNS_PER_WORKER} runs each, dividing --runs; "
                        "1 with --resume)")
    p.add_argument("--backend", choices=["local", "ray"], default="local",
                   help="where the --workers shards run: processes on this machine (local) or Ray tasks "
                        "(recipes/ray_backend.py; needs the ray extra)")
    p.add_argument("--ray-address", default=None, metavar="HOST:PORT",
                   help="--backend ray: the cluster to join (ray start --head prints it; default: "
                        "RAY_ADDRESS, else a local Ray instance with this machine's cores)")
    return p


def run_folder_error(folder: Path, needs: str) -> str | None:
    """Why ``folder`` is not a run folder with ``config.json`` and ``needs``, or ``None``."""
    if not folder.exists():
        return f"{folder}: no such folder"
    if not folder.is_dir():
        return f"{folder}: not a folder"
    missing = [n for n in ("config.json", needs) if not (folder / n).is_file()]
    if missing:
        return f"{folder}: not a run folder (it has no {' or '.join(missing)})"
    return None
