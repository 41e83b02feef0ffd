"""Reading a training workdir: which step, its config, its variables.

Layout (written by :class:`lccnet_jax.train.checkpoint.Checkpointer`)::

    workdir/config.json              the run's config (JSON)
    workdir/checkpoints/<step>/      one orbax checkpoint per saved step:
        state/   TrainState (params, batch_stats, opt_state, step, key)
        data/    {"iterator": grain iterator state}   (JSON)
        config/  the config (JSON), so a checkpoint folder is self-describing
        meta/    {"step", "val_score", validation metrics}  (JSON)

A step is complete when its folder is named by the number and holds orbax's
``commit_success.txt`` (orbax writes ``<step>.orbax-checkpoint-tmp-*``, the
marker, then renames it): :func:`is_complete_step`, the one definition that
reading a workdir and training (resuming, removing what a killed save left)
both use. The best step is the validated one with the lowest ``val_score``,
the latest of equal ones: :func:`best_step`, which also decides which step
training keeps as the best.

Damage: a step saved complete may be damaged later on disk (a file
truncated, zeroed or deleted by a full or flaky filesystem). Every save
records a SHA-256 digest of each part of the state in ``meta/``
(:func:`state_digests`); reading a step (:func:`read_variables`) checks the
parts it reads against it, and any read failure or mismatch is a
:class:`~lccnet_jax.errors.DamagedCheckpointError` naming the step and what
was wrong (:func:`damage_reason`). :func:`preferred_steps` lists the steps
in the order a reader that was given no step tries them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import pathlib
import re
import sys
import tempfile
import time
from typing import Any, Mapping

import jax
import numpy as np

from lccnet_jax.errors import CheckpointError, DamagedCheckpointError

PathLike = str | os.PathLike

CHECKPOINTS = "checkpoints"
CONFIG_JSON = "config.json"
COMMIT_FILE = "commit_success.txt"  # orbax's marker of a complete save
DIGEST = "digest"  # meta/ key: {part: SHA-256 hex} of the saved state (state_digests)


class _QuietOrbax(logging.Filter):
    """Drops orbax's expected warnings: a save without metrics, read-only access, metadata loading does not need."""

    _EXPECTED = ("Metadata file does not exist", "did not provide metrics", "read_only=True", "is read only")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(e in message for e in self._EXPECTED)


logging.getLogger("absl").addFilter(_QuietOrbax())


def is_complete_step(path: PathLike) -> bool:
    """True for one completely saved step: a folder named by its number that holds orbax's commit marker."""
    path = pathlib.Path(path)
    return path.name.isdigit() and path.is_dir() and (path / COMMIT_FILE).exists()


def complete_steps(checkpoints_dir: PathLike) -> dict[int, pathlib.Path]:
    """``{step: folder}`` of the complete steps in ``checkpoints_dir``, in step order (empty if none or no folder)."""
    steps = {int(p.name): p for p in _children(pathlib.Path(checkpoints_dir)) if is_complete_step(p)}
    return dict(sorted(steps.items()))


def val_score(meta: Any) -> float | None:
    """The validation score of a step's metadata dict (``meta/``), None for a step saved without validation."""
    return float(meta["val_score"]) if isinstance(meta, dict) and "val_score" in meta else None


def best_step(scores: Mapping[int, float]) -> int | None:
    """The best of the validated steps ``{step: val_score}``: the lowest score, the latest of equal ones."""
    return min(scores, key=lambda s: (scores[s], -s)) if scores else None


def is_workdir(path: PathLike) -> bool:
    """True for a training workdir, its ``checkpoints/`` folder, or one step folder."""
    path = pathlib.Path(path)
    return is_complete_step(path) or (path / CHECKPOINTS).is_dir() or bool(complete_steps(path))


def _children(path: pathlib.Path) -> list[pathlib.Path]:
    return sorted(path.iterdir()) if path.is_dir() else []


def tree_digest(tree: Any) -> str:
    """SHA-256 (hex) of a pytree of arrays: every leaf's path, dtype, shape and bytes, in path order."""
    h = hashlib.sha256()
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    named = sorted((jax.tree_util.keystr(path, simple=True, separator="/"), leaf) for path, leaf in leaves)
    for name, leaf in named:
        if jax.dtypes.issubdtype(getattr(leaf, "dtype", None), jax.dtypes.prng_key):
            leaf = jax.random.key_data(leaf)  # a typed key's bits
        value = np.ascontiguousarray(np.asarray(leaf))
        h.update(f"{name}|{value.dtype.str}|{value.shape}|".encode())
        h.update(value.tobytes())
    return h.hexdigest()


def state_digests(parts: Mapping[str, Any]) -> dict[str, str]:
    """``{part: tree_digest}`` of each part of a train state (host or device arrays)."""
    return {name: tree_digest(jax.device_get(tree)) for name, tree in parts.items()}


def read_meta(step_dir: PathLike) -> dict:
    """A step's ``meta/`` record (step, validation metrics, digests).

    Raises:
      DamagedCheckpointError: the file is missing or not valid JSON.
    """
    path = pathlib.Path(step_dir) / "meta" / "metadata"
    try:
        meta = json.loads(path.read_text())
    except (FileNotFoundError, ValueError) as err:
        raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: {path} cannot be read "
                                     f"({err.strerror if isinstance(err, OSError) else 'not valid JSON'})") from None
    except OSError as err:  # a permission or I/O error: says nothing about the file
        raise CheckpointError(f"checkpoint {step_dir}: {path} cannot be read ({err.strerror or err})") from err
    if not isinstance(meta, dict):
        raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: {path} holds no record")
    return meta


def check_digests(step_dir: PathLike, parts: Mapping[str, Any]) -> None:
    """Raises :class:`DamagedCheckpointError` when a restored part differs from its digest at save time.

    A step saved before digests were recorded has none to check.
    """
    saved = read_meta(step_dir).get(DIGEST)
    if not saved:
        return
    for name, tree in parts.items():
        if name in saved and tree_digest(tree) != saved[name]:
            raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: the {name} read back differ from what "
                                         "was saved (digest mismatch)")


_OCDBT_READ = re.compile(r'Error reading "([^"]+)" in OCDBT database at local file "([^"]+)"')


# tensorstore status codes that a read of a committed step's files reports when those files are damaged
# (cut short, overwritten, gone); any other code (PERMISSION_DENIED, RESOURCE_EXHAUSTED, UNAVAILABLE, ...) is not
# damage of the step.
DAMAGE_CODES = ("DATA_LOSS", "OUT_OF_RANGE", "NOT_FOUND", "FAILED_PRECONDITION", "INVALID_ARGUMENT")
# The files orbax reads to restore a step's state, and a training step as a whole (relative to the step folder);
# one missing is damage.
STATE_FILES = ("state/_METADATA", "state/manifest.ocdbt")
REQUIRED_FILES = ("_CHECKPOINT_METADATA", *STATE_FILES, "data/metadata")


def _error_chain(err: BaseException) -> list[BaseException]:
    chain, e = [], err
    while e is not None and len(chain) < 8:  # the tensorstore message may sit in a chained cause
        chain.append(e)
        e = e.__cause__ or e.__context__
    return chain


def missing_files(step_dir: PathLike, names: tuple[str, ...] = REQUIRED_FILES) -> list[str]:
    """The files of ``names`` (default :data:`REQUIRED_FILES`) that a committed step folder lacks."""
    step_dir = pathlib.Path(step_dir)
    return [name for name in names if not (step_dir / name).is_file()]


def is_damage(err: BaseException, step_dir: PathLike) -> bool:
    """Whether an error restoring a committed step says that the step's own files are damaged.

    Damage: a tensorstore read of the step's database failing with one of
    :data:`DAMAGE_CODES`, a JSON file of the step that does not parse, or a
    file inside the step folder not found. Anything else (out of memory, a
    permission or transient I/O error, a model or sharding mismatch) is not:
    it says nothing about the files.
    """
    step_dir = pathlib.Path(step_dir).resolve()
    for e in _error_chain(err):
        if isinstance(e, json.JSONDecodeError):
            return True
        if isinstance(e, FileNotFoundError) and e.filename and pathlib.Path(e.filename).resolve().is_relative_to(step_dir):
            return True
        found = _OCDBT_READ.search(str(e))
        if found and str(e).split(":", 1)[0].strip() in DAMAGE_CODES:
            return True
    return False


def damage_reason(err: BaseException) -> str:
    """One line saying which file or array of a step could not be read, from an orbax / tensorstore error."""
    for e in _error_chain(err):
        text = str(e)
        found = _OCDBT_READ.search(text)
        if found:
            code = text.split(":", 1)[0].strip()
            return f"array {found.group(1).split('/')[0]} in {found.group(2).rstrip('/')} cannot be read ({code})"
    text = str(err)
    if isinstance(err, OSError) and err.filename:
        return f"{err.filename}: {err.strerror or type(err).__name__}"
    first = text.strip().splitlines()[0] if text.strip() else type(err).__name__
    return f"{type(err).__name__}: {first[:200]}"


def preferred_steps(path: PathLike) -> list[pathlib.Path]:
    """The complete steps of a workdir in the order a reader given no step tries them.

    The validated steps best first (:func:`best_step`'s order: lowest score,
    the latest of equal ones), then the others latest first. ``path`` is a
    workdir or its ``checkpoints/`` folder.

    Raises:
      FileNotFoundError: nothing saved there.
    """
    path = pathlib.Path(path).expanduser().resolve()
    root = path / CHECKPOINTS if (path / CHECKPOINTS).is_dir() else path
    steps = complete_steps(root)
    if not steps:
        raise FileNotFoundError(f"no complete checkpoint in {root}")
    scores = {s: _val_score(p) for s, p in steps.items()}
    validated = sorted((s for s in steps if scores[s] is not None), key=lambda s: (scores[s], -s))
    others = sorted((s for s in steps if scores[s] is None), reverse=True)
    return [steps[s] for s in validated + others]


def _val_score(step_dir: pathlib.Path) -> float | None:
    try:
        meta = json.loads((step_dir / "meta" / "metadata").read_text())
    except (OSError, ValueError):
        return None
    return val_score(meta)


def resolve_step(path: PathLike, step: int | str | None = None) -> pathlib.Path:
    """The folder of one saved step.

    Args:
      path: a workdir, its ``checkpoints/`` folder, or one step's folder.
      step: an int, ``"latest"``, ``"best"`` (:func:`best_step`), or None
        (best if any step was validated, else latest). Ignored for a step folder.

    Raises:
      FileNotFoundError: nothing saved there, or the requested step is missing.
      CheckpointError: a bad ``step``.
    """
    path = pathlib.Path(path).expanduser().resolve()
    if not path.exists():
        raise FileNotFoundError(f"checkpoint folder {path} does not exist")
    if is_complete_step(path):
        return path
    root = path / CHECKPOINTS if (path / CHECKPOINTS).is_dir() else path
    steps = complete_steps(root)
    if not steps:
        raise FileNotFoundError(f"no complete checkpoint in {root}")
    scores = {s: v for s, v in ((s, _val_score(p)) for s, p in steps.items()) if v is not None}
    if step is None:
        step = "best" if scores else "latest"
    if step == "latest":
        return steps[max(steps)]
    if step == "best":
        if not scores:
            raise FileNotFoundError(f"no validated checkpoint in {root} (steps {sorted(steps)}); use step='latest'")
        return steps[best_step(scores)]
    if isinstance(step, str) and step.isdigit():
        step = int(step)
    if isinstance(step, (int, np.integer)) and not isinstance(step, bool):
        if int(step) not in steps:
            raise FileNotFoundError(f"no checkpoint for step {step} in {root}; saved steps: {sorted(steps)}")
        return steps[int(step)]
    raise CheckpointError(f"step must be an int, 'latest', 'best' or None, got {step!r}")


def read_config(step_dir: PathLike) -> dict:
    """The training config saved with a checkpoint step (a dict).

    Raises:
      FileNotFoundError: the folder has no ``config/`` (not a training step).
      DamagedCheckpointError: the saved config is missing from ``config/`` or cannot be read.
    """
    path = pathlib.Path(step_dir) / "config" / "metadata"
    if not path.parent.is_dir():  # not saved by training (a damaged step still has its config folder)
        raise FileNotFoundError(f"{step_dir} has no saved config ({path} missing)")
    try:
        config = json.loads(path.read_text())
    except (FileNotFoundError, ValueError) as err:
        why = err.strerror if isinstance(err, OSError) else "not valid JSON"
        raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: {path} cannot be read ({why})") from None
    except OSError as err:  # a permission or I/O error: says nothing about the file
        raise CheckpointError(f"checkpoint {step_dir}: {path} cannot be read ({err.strerror or err})") from err
    if not isinstance(config, dict):
        raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: {path} holds no config")
    return config


def strip_metadata(tree: Any) -> Any:
    """orbax metadata tree -> nested dicts / lists of leaves with ``.shape``."""
    if hasattr(tree, "shape") and not hasattr(tree, "items"):
        return tree
    if hasattr(tree, "items"):
        return {k: strip_metadata(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [strip_metadata(v) for v in tree]
    return tree


def saved_shapes(step_dir: PathLike) -> dict:
    """``{"params", "batch_stats"}`` metadata leaves (with ``.shape``) of a step, nothing read."""
    import orbax.checkpoint as ocp

    if not (pathlib.Path(step_dir) / "state").is_dir():
        raise CheckpointError(f"{step_dir}: no saved state/ (not an LCCNet training checkpoint?)")
    metadata = ocp.PyTreeCheckpointer().metadata(pathlib.Path(step_dir) / "state")
    tree = getattr(metadata, "item_metadata", metadata)
    tree = getattr(tree, "tree", tree)
    missing = [k for k in ("params", "batch_stats") if k not in tree]
    if missing:
        raise CheckpointError(f"{step_dir}: the saved state has no {missing} (not an LCCNet training checkpoint?)")
    return {k: strip_metadata(tree[k]) for k in ("params", "batch_stats")}


def read_variables(step_dir: PathLike) -> dict:
    """``{"params", "batch_stats"}`` of one step, as host numpy arrays (the optimiser state is not read).

    Raises:
      CheckpointError: not a training checkpoint.
      DamagedCheckpointError: a file of the step cannot be read, or what it
        holds differs from what was saved (:func:`check_digests`).
    """
    import orbax.checkpoint as ocp

    step_dir = pathlib.Path(step_dir)
    try:
        subset = saved_shapes(step_dir)
        restore_args = jax.tree_util.tree_map(lambda _: ocp.RestoreArgs(restore_type=np.ndarray), subset)
        with quiet_failed_reads():
            restored = ocp.PyTreeCheckpointer().restore(
                step_dir / "state",
                args=ocp.args.PyTreeRestore(item=subset, restore_args=restore_args, partial_restore=True),
            )
    except DamagedCheckpointError:
        raise
    except CheckpointError as err:
        if (step_dir / "state").is_dir() and (step_dir / COMMIT_FILE).exists():
            raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: {err}") from None
        raise
    except Exception as err:  # orbax / tensorstore report a damaged file with any of several types
        if is_damage(err, step_dir) or missing_files(step_dir, STATE_FILES):
            raise DamagedCheckpointError(f"checkpoint {step_dir} is damaged: {damage_reason(err)}") from None
        raise CheckpointError(f"checkpoint {step_dir} could not be read ({damage_reason(err)}); it does not read "
                              "as damaged") from err
    variables = {"params": restored["params"], "batch_stats": restored["batch_stats"]}
    check_digests(step_dir, variables)
    return variables


class CapturedStderr:
    """Redirects file descriptor 2 into a temporary file between :meth:`start` and :meth:`stop`.

    A failed orbax save prints one traceback per abandoned array write (from
    tensorstore's threads, at the C level, during the save and while the
    manager closes). :meth:`stop` replays what was captured when nothing went
    wrong; after a failure :meth:`divert` keeps it, and what follows until
    :meth:`stop`, in a log file, so that the run ends with one error line and
    the details stay readable.
    """

    def __init__(self):
        self._saved_fd, self._file = None, None

    def start(self) -> None:
        sys.stderr.flush()
        self._file = tempfile.TemporaryFile()
        self._saved_fd = os.dup(2)
        os.dup2(self._file.fileno(), 2)

    def divert(self, name: str) -> str | None:
        """Moves what was captured to ``<tempdir>/name`` and keeps capturing there; returns its path (None: failed)."""
        if self._saved_fd is None:
            return None
        sys.stderr.flush()
        path = pathlib.Path(tempfile.gettempdir()) / name
        try:
            log = open(path, "wb")
        except OSError:
            return None
        self._file.seek(0)
        log.write(self._file.read())
        log.flush()
        os.dup2(log.fileno(), 2)
        self._file.close()
        self._file = log
        return str(path)

    def settle(self, *, quiet_s: float = 1.0, limit_s: float = 10.0) -> None:
        """Waits until nothing was written for ``quiet_s`` (at most ``limit_s``): tensorstore's threads end."""
        if self._saved_fd is None:
            return
        t0, last, since = time.monotonic(), -1, time.monotonic()
        while time.monotonic() - t0 < limit_s:
            size = os.fstat(self._file.fileno()).st_size
            if size != last:
                last, since = size, time.monotonic()
            elif time.monotonic() - since >= quiet_s:
                return
            time.sleep(0.1)

    def stop(self, *, replay: bool, keep=None) -> None:
        """Restores fd 2; with ``replay``, writes what was captured to it (``keep(bytes) -> bytes`` first, if given)."""
        if self._saved_fd is None:
            return
        sys.stderr.flush()
        os.dup2(self._saved_fd, 2)
        os.close(self._saved_fd)
        self._saved_fd = None
        if replay and not self._file.closed:
            self._file.seek(0)
            data = self._file.read()
            if keep is not None:
                data = keep(data)
            view = memoryview(data)
            while view:
                view = view[os.write(2, view):]
        self._file.close()


# The pieces of what tensorstore's read threads print when they finish after orbax's event loop has closed on a
# failed read: a "RuntimeError: Event loop is closed" traceback per thread, their lines interleaved.
_CLOSED_LOOP_PIECES = re.compile(
    rb"Traceback \(most recent call last\):|File \"[^\"]*asyncio[^\"]*\", line \d+, in \w+|self\._check_closed\(\)"
    rb"|raise RuntimeError\('Event loop is closed'\)|RuntimeError:|Event loop is closed")


def _without_closed_loop_tracebacks(data: bytes) -> bytes:
    """``data`` less its lines made only of :data:`_CLOSED_LOOP_PIECES` (and blanks)."""
    return b"".join(line for line in data.splitlines(keepends=True) if _CLOSED_LOOP_PIECES.sub(b"", line).strip())


class quiet_failed_reads:
    """Keeps a damaged step's failed read to its one error.

    Silences asyncio's report of orbax's abandoned read tasks and captures fd 2
    while the read runs; when it fails, waits until tensorstore's remaining
    reads have finished (they print ``RuntimeError: Event loop is closed``
    tracebacks once orbax's loop is gone) and drops those tracebacks. Anything
    else written meanwhile is passed on.
    """

    def __enter__(self):
        self._log = logging.getLogger("asyncio")
        self._filter = logging.Filter("\0")  # passes no logger's records
        self._log.addFilter(self._filter)
        self._capture = CapturedStderr()
        self._capture.start()
        return self

    def __exit__(self, exc_type, *exc):
        try:
            if exc_type is not None:
                self._capture.settle(quiet_s=0.5, limit_s=5.0)
            self._capture.stop(replay=True, keep=_without_closed_loop_tracebacks if exc_type is not None else None)
        finally:
            self._log.removeFilter(self._filter)
        return False
