"""Console scripts: ``kfrl-train``, ``kfrl-eval``, ``kfrl-report``, ``kfrl-sweep``.

Each command's arguments are a frozen dataclass with a docstring per field; the argparse parser
is built from the fields (type, default, docstring as help), so ``--help`` documents itself and
the dataclass is the one place an option is defined. ``python -m training.cli train ...`` runs
the same commands (the sweep uses it to start its jobs).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import json
import logging
import sys
import textwrap
import types
import typing
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: Field name -> flag, where the plural field reads better as a singular flag.
_FLAG_NAMES = {"seed": "--seed", "hparam": "--hparam", "source": None, "run_dirs": None}


def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings (the string literal right under a field) of a dataclass."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for prev, node in itertools.pairwise(body):
        if (isinstance(prev, ast.AnnAssign) and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)):
            docs[prev.target.id] = " ".join(node.value.value.split())
    return docs


def _unwrap_optional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp


def build_parser(cls: type, prog: str, positional: Sequence[str] = ()) -> argparse.ArgumentParser:
    """An argparse parser for dataclass ``cls``: bools get --x/--no-x, tuples take several
    values, fields named in ``positional`` are positional arguments."""
    doc = inspect.getdoc(cls) or ""
    p = argparse.ArgumentParser(prog=prog, description=doc,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        tp = _unwrap_optional(hints[f.name])
        help_ = docs.get(f.name, "")
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        kw: dict[str, Any] = {"help": help_}
        origin = typing.get_origin(tp)
        if origin is tuple:
            elem = typing.get_args(tp)[0]
            kw.update(nargs="+" if f.name in positional else "*", type=elem, default=default)
        elif tp is bool:
            kw.update(action=argparse.BooleanOptionalAction, default=default)
        else:
            kw.update(type=tp, default=default)
        if f.name in positional:
            kw.pop("default", None) if kw.get("nargs") == "+" else None
            p.add_argument(f.name, **kw)
        else:
            flag = _FLAG_NAMES.get(f.name) or "--" + f.name.replace("_", "-")
            p.add_argument(flag, dest=f.name, **kw)
    return p


def parse_into(cls: type, argv: Sequence[str] | None, prog: str,
               positional: Sequence[str] = (),
               setup: Callable[[argparse.ArgumentParser], None] | None = None) -> Any:
    """Parse ``argv`` into a ``cls`` instance; a config error exits 2 with the message.
    ``setup`` may add arguments or change the defaults before parsing."""
    p = build_parser(cls, prog, positional)
    if setup is not None:
        setup(p)
    ns = p.parse_args(argv)
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(ns, f.name)
        values[f.name] = tuple(v) if isinstance(v, list) else v
    try:
        return cls(**values)
    except ValueError as e:
        p.error(str(e))


def _setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


# --------------------------------------------------------------------------- commands


_FROM_MANIFEST_HELP = ("train with the config an exported policy's manifest records (kfrl-export; "
                       "its one seed, run id <run_id>_repro); flags given as well override it")


def _from_manifest_setup(argv: Sequence[str]) -> Callable[[argparse.ArgumentParser], None]:
    """The train parser's ``--from-manifest``: documented in ``--help``; given, the manifest's
    training config becomes the defaults (``ProvenanceError`` for a manifest without one)."""
    from training.provenance import train_args_from_manifest

    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--from-manifest", type=Path)
    manifest = pre.parse_known_args(argv)[0].from_manifest
    defaults = train_args_from_manifest(manifest) if manifest is not None else {}

    def setup(p: argparse.ArgumentParser) -> None:
        p.add_argument("--from-manifest", type=Path, metavar="MANIFEST_JSON",
                       help=_FROM_MANIFEST_HELP)
        p.set_defaults(**defaults)

    return setup


def train_main(argv: Sequence[str] | None = None) -> int:
    from training.provenance import ProvenanceError
    from training.train import TrainConfig, TrainError, train

    _setup_logging(verbose=True)
    argv = list(sys.argv[1:] if argv is None else argv)
    code, setup = _guarded("kfrl-train", ProvenanceError, lambda: _from_manifest_setup(argv))
    if code != 0:
        return code
    cfg = parse_into(TrainConfig, argv, "kfrl-train", setup=setup)
    code, results = _guarded("kfrl-train", TrainError, lambda: train(cfg))
    if code != 0:
        return code
    for r in results:
        print(f"{r.run_id}: {r.total_timesteps} steps, {r.n_episodes} episodes, "
              f"training success {r.success_rate:.3f}, {r.wall_time_s:.1f} s -> {r.run_dir}")
    return 0


def _guarded(prog: str, error: type[Exception], call: Callable[[], Any]) -> tuple[int, Any]:
    """(0, result) or, on the command's own input error, its message and (2, None)."""
    try:
        return 0, call()
    except error as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2, None


def eval_main(argv: Sequence[str] | None = None) -> int:
    from training.evaluate import EvalConfig, EvalError, run_eval

    _setup_logging()
    cfg = parse_into(EvalConfig, argv, "kfrl-eval", positional=("source",))
    code, result = _guarded("kfrl-eval", EvalError, lambda: run_eval(cfg))
    if code == 0:
        print(result["markdown"])
    return code


def report_main(argv: Sequence[str] | None = None) -> int:
    from training.report import ReportConfig, ReportError, make_report

    _setup_logging()
    cfg = parse_into(ReportConfig, argv, "kfrl-report", positional=("run_dirs",))
    code, out = _guarded("kfrl-report", ReportError, lambda: make_report(cfg))
    if code == 0:
        print(out["markdown"])
        print("wrote: " + ", ".join(str(Path(p)) for p in out["files"]))
    return code


def sweep_main(argv: Sequence[str] | None = None) -> int:
    from training.sweep import SweepConfig, SweepError, run_sweep

    _setup_logging(verbose=True)
    cfg = parse_into(SweepConfig, argv, "kfrl-sweep")
    code, summary = _guarded("kfrl-sweep", SweepError, lambda: run_sweep(cfg))
    if code != 0:
        return code
    print(json.dumps(summary, indent=2))
    return 0 if not summary["failed"] else 1


COMMANDS = {"train": train_main, "eval": eval_main, "report": report_main, "sweep": sweep_main}


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] not in COMMANDS:
        print(f"usage: python -m training.cli {{{','.join(COMMANDS)}}} ...", file=sys.stderr)
        return 2
    return COMMANDS[args[0]](args[1:])


if __name__ == "__main__":
    raise SystemExit(main())
