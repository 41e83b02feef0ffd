"""Train one LCCNet range model.

    python train.py                                     # synthetic scenes, range 1, CPU-sized (configs/common.py)
    python train.py --config configs/synthetic.py:2                    # range 2, from runs/synthetic_range_1
    python train.py --config configs/kitti.py:1 --config.data.manual_dir=/data/kitti/odometry
    python train.py --config configs/smoke.py --config.workdir=runs/smoke --config.train.steps=20

Any config field can be overridden with ``--config.<section>.<field>=value``;
an unknown field is an error. Re-running with the same workdir resumes from
its latest checkpoint. Multi-process: set ``--config.distributed.*`` (or
``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID``) and
start one process per host. TensorBoard: ``tensorboard --logdir <workdir>``.
"""

from __future__ import annotations

import faulthandler
import os
import pathlib
import sys

PROG = "train.py"
DEFAULT_CONFIG = pathlib.Path(__file__).resolve().parent / "configs" / "common.py"


def _main(argv: list[str] | None) -> int:
    from absl import flags, logging

    from lccnet_jax import cli
    from lccnet_jax.errors import ConfigError

    argv = list(sys.argv[1:] if argv is None else argv)
    fv = cli.new_flags()
    cli.define_config_flag(fv, argv, default=DEFAULT_CONFIG, help_="training config file (configs/*.py[:arg])")
    positional = cli.parse(fv, argv, prog=PROG, doc=__doc__, positional=True)
    if positional is None:
        return 0
    if positional:
        raise ConfigError(f"unexpected arguments: {' '.join(positional)}")
    config = cli.config(fv)
    from lccnet_jax.train.loop import enable_compilation_cache, train_and_evaluate

    # Library log records (orbax, jax) in absl's format at WARNING and above (orbax logs every file it writes at
    # INFO); absl's own flags keep their defaults.
    logging.use_absl_handler()
    if not flags.FLAGS.is_parsed():
        flags.FLAGS.mark_as_parsed()
    logging.set_verbosity(logging.WARNING)
    try:
        faulthandler.enable()  # a crash in native code (XLA, a data reader) still prints the Python stacks
    except (AttributeError, ValueError, OSError):
        pass  # stderr is no file (an embedding program's stream)
    enable_compilation_cache(config.compilation_cache_dir)
    summary = train_and_evaluate(config)
    if summary:
        print(
            "final validation: median {err_t_cm_median:.2f} cm / {err_r_deg_median:.3f} deg, "
            "mean {err_t_cm_mean:.2f} cm / {err_r_deg_mean:.3f} deg".format(**summary)
        )
    return 0


def main(argv: list[str] | None = None) -> int:
    """The command line; ``argv`` without the program name (default ``sys.argv[1:]``). A user's mistake
    (:data:`lccnet_jax.errors.USER_ERRORS`) ends in one ``train.py: error: ...`` line and exit status 1."""
    from lccnet_jax import cli

    return cli.entry_point(PROG, _main)(argv)


if __name__ == "__main__":
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")
    sys.exit(main())
