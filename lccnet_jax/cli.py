"""Command-line plumbing shared by the entry points: absl flags, the chain's flags, one-line errors.

Every command line (``train.py``, ``eval.py``, ``python -m lccnet_jax.calibrate``,
``python -m lccnet_jax.convert``) takes absl flags, ``--name=value`` with
underscores; a flag given several times (``--checkpoints``) is a list, so
``--checkpoints=runs/synthetic_range_{1,2,3,4,5}`` (shell brace expansion)
names five stages. A user's mistake (:data:`lccnet_jax.errors.USER_ERRORS`)
is printed as one line naming the argument or file, exit status 1; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations

import sys
from typing import Callable, Sequence

from absl import flags, logging

from lccnet_jax import checkpoints
from lccnet_jax.errors import USER_ERRORS, ConfigError


def new_flags() -> flags.FlagValues:
    """A private flag registry (commands can be imported side by side, e.g. in tests)."""
    return flags.FlagValues()


def define_chain_flags(fv: flags.FlagValues, *, required: bool = True) -> None:
    """The stage chain and its input preparation (default: as the checkpoints were trained)."""
    flags.DEFINE_multi_string("checkpoints", None, "stage checkpoint, once per stage (largest range first), "
                              "or one stacked export", flag_values=fv)
    flags.DEFINE_integer("single_range", None, "use the single checkpoint for this many stages", flag_values=fv)
    flags.DEFINE_string("step", None, "training step of each workdir: an int, 'best' or 'latest' "
                        "(default: best if validated, else latest)", flag_values=fv)
    flags.DEFINE_integer("num_points", None, "points per cloud after padding / cropping "
                         "(default: the checkpoint's training value)", flag_values=fv)
    flags.DEFINE_list("canvas_hw", None, "image canvas H,W (default: the checkpoint's training value)", flag_values=fv)
    if required:
        flags.mark_flag_as_required("checkpoints", flag_values=fv)


def load_chain(fv: flags.FlagValues) -> tuple[checkpoints.Chain, checkpoints.Inputs, list[str]]:
    """The chain of ``--checkpoints``, the inputs to prepare, and the overrides (each logged as a warning)."""
    canvas_hw = None
    if fv.canvas_hw is not None:
        if len(fv.canvas_hw) != 2 or not all(v.strip().isdigit() and int(v) > 0 for v in fv.canvas_hw):
            raise ConfigError(f"--canvas_hw must be two positive ints H,W, got {','.join(fv.canvas_hw)!r}")
        canvas_hw = tuple(int(v) for v in fv.canvas_hw)
    if fv.num_points is not None and fv.num_points < 1:
        raise ConfigError(f"--num_points must be >= 1, got {fv.num_points}")
    chain = checkpoints.load_chain(fv.checkpoints, repeat=fv.single_range, step=fv.step)
    inputs, notes = checkpoints.override(chain.inputs, num_points=fv.num_points, canvas_hw=canvas_hw)
    for note in notes:
        logging.warning("input preparation: %s", note)
    return chain, inputs, notes


def parse(fv: flags.FlagValues, argv: Sequence[str] | None, *, prog: str, doc: str) -> list[str] | None:
    """Parses ``argv`` (without the program name) into ``fv``; returns the positional arguments.

    Returns None after printing the help for ``--help``.

    Raises:
      ConfigError: an unknown flag, a bad value or a missing required flag.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("-h", "--help", "--helpfull") for a in argv):
        print(f"{doc}\nflags:\n{fv.get_help()}")
        return None
    try:
        positional = fv([prog, *argv])[1:]
        fv.validate_all_flags()
    except flags.Error as err:
        raise ConfigError(f"{err} (see {prog} --help)") from None
    return positional


def run(prog: str, body: Callable[[], int]) -> int:
    """Runs ``body``; a user's mistake becomes ``<prog>: error: <message>`` on stderr and exit status 1."""
    try:
        return body()
    except USER_ERRORS as err:
        print(f"{prog}: error: {err}", file=sys.stderr)
        return 1


def entry_point(prog: str, body: Callable[[list[str] | None], int]) -> Callable[[list[str] | None], int]:
    """``main(argv=None) -> exit status`` of a command whose ``body(argv)`` parses ``argv`` (no program name)."""

    def main(argv: list[str] | None = None) -> int:
        return run(prog, lambda: body(argv))

    main.__doc__ = f"The command line {prog}; ``argv`` without the program name (default ``sys.argv[1:]``)."
    return main
