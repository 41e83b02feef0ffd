"""Fault injection: SIGKILL the real ``train.py`` at random moments, restart it, compare with an uninterrupted run.

    python benchmarks/fault_injection.py                      # 24 kills, seed 0, then the disk faults
    python benchmarks/fault_injection.py --kills=40 --seed=3 --out=/tmp/fi
    python benchmarks/fault_injection.py --kills=0            # the disk faults only

Two chains of runs, each against its own uninterrupted reference run of the
same command:

- ``random``: ``configs/smoke.py`` (noise frames), 40 steps, a checkpoint
  every 2 steps and a validation every 4, 2 checkpoints kept (so old steps
  are removed during saves). Kills drawn from ``save`` (0-0.4 s after the
  1st, 2nd or 3rd new ``<step>.orbax-checkpoint-tmp`` folder of the launch
  appeared: the save is under way), ``validation`` (0-0.5 s after the train
  row of the 1st or 2nd validation step of the launch was logged: the
  validation pass is running), ``start`` (0-6 s after launch: imports,
  restore, compile) and ``anywhere`` (0-6 s after the first step).
- ``build``: ``configs/smoke.py:synthetic`` with a fresh private TFDS
  ``data_dir``: kills while the ``tiny`` dataset is built on first use (TFDS's
  ``incomplete.*`` folder exists), then the run completes.

The moments are drawn with a seeded ``random.Random`` (weights: save 0.35,
validation 0.2, build 0.15, start 0.15, anywhere 0.15). After each kill the
same command runs again. At the end every array of the saved train state
(parameters, Adam moments, BatchNorm statistics, step, RNG key) and the data
iterator position of the last checkpoint must equal the reference bit for
bit. Prints each kill's moment and what the next start did, and a summary;
exits 1 when a restart crashed or a final state differs. No timing is
asserted.

Then faults on disk, each against the ``random`` reference (every
checkpoint kept):

- ``damaged``: the run as it stood after step 20, its newest step damaged
  (the largest array file, the state's ``_METADATA``, ``meta/``, the data
  position; each truncated, zeroed and deleted): the same command must
  report the step in one warning line, resume from the step before and end
  bit-identical to the reference;
- ``disk full``: the same run on a tmpfs left with less room than one
  checkpoint (root only): one error line naming the folder, the previous step
  still readable; after the space is freed the same command ends
  bit-identical;
- ``bad record``: the ``tiny`` dataset's train shard with 4 KiB zeroed in the
  middle: one error line naming the shard file, no traceback, nothing written
  to the workdir's checkpoints lost;
- ``nan record``: one record of the noise frames with a NaN point (the real
  pipeline, in a child process): its step is skipped and counted, the run ends.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import threading
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
WEIGHTS = {"save": 0.35, "validation": 0.2, "build": 0.15, "start": 0.15, "anywhere": 0.15}
CHECKPOINT_EVERY, VAL_EVERY = 2, 4  # of both chains (a validation step is saved too)


def train_command(workdir: pathlib.Path, *, chain: str, steps: int, cache_dir: pathlib.Path,
                  data_dir: pathlib.Path | None = None) -> list[str]:
    config = "configs/smoke.py" if chain == "random" else "configs/smoke.py:synthetic"
    cmd = [
        sys.executable, str(REPO / "train.py"), "--config", str(REPO / config),
        f"--config.workdir={workdir}", f"--config.compilation_cache_dir={cache_dir}",
        f"--config.train.steps={steps}", f"--config.train.checkpoint_every={CHECKPOINT_EVERY}", f"--config.val.every={VAL_EVERY}",
        "--config.train.keep_checkpoints=2", "--config.train.progress_bar=False",
    ]
    if data_dir is not None:
        cmd.append(f"--config.data.data_dir={data_dir}")
    return cmd


class Watch:
    """What one launch has done so far: its stdout, new orbax temporary folders, new metric rows."""

    def __init__(self, workdir: pathlib.Path, data_dir: pathlib.Path | None):
        self.workdir, self.data_dir = workdir, data_dir
        self.t0 = time.monotonic()
        self.stale = set(self._tmp_names())
        self.rows_at_start = len(self._rows())

    def _tmp_names(self) -> list[str]:
        ckpts = self.workdir / "checkpoints"
        return [p.name for p in ckpts.glob("*.orbax-checkpoint-tmp*")] if ckpts.is_dir() else []

    def _rows(self) -> list[dict]:
        path = self.workdir / "metrics.jsonl"
        if not path.exists():
            return []
        rows = []
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return rows

    def new_tmp(self) -> str | None:
        names = set(self._tmp_names())
        self.stale &= names  # a leftover that was removed and then written again counts as new
        fresh = sorted(names - self.stale)
        return fresh[0] if fresh else None

    def new_rows(self) -> list[dict]:
        return self._rows()[self.rows_at_start:]

    def building(self) -> bool:
        return self.data_dir is not None and any(self.data_dir.glob("lccnet_synthetic/*/incomplete.*"))

    def elapsed(self) -> float:
        return time.monotonic() - self.t0


def trigger(kind: str, rng: random.Random):
    """A function of a :class:`Watch` that returns a description once it is time to kill, else None.

    ``save`` and ``validation`` target the 1st to 3rd (1st or 2nd) one of the launch, so that
    the chain also gets past its checkpoints.
    """
    delay = {"save": rng.uniform(0.0, 0.4), "validation": rng.uniform(0.0, 0.5), "build": rng.uniform(0.0, 3.0),
             "start": rng.uniform(0.0, 6.0), "anywhere": rng.uniform(0.0, 6.0)}[kind]
    nth = {"save": rng.randint(1, 3), "validation": rng.randint(1, 2)}.get(kind, 1)
    armed: dict = {"saves": []}

    def ready(w: Watch) -> str | None:
        if "at" not in armed:
            if kind == "save" and (name := w.new_tmp()) and name not in armed["saves"]:
                armed["saves"].append(name)
                if len(armed["saves"]) == nth:
                    armed.update(at=w.elapsed(), what=f"save {nth} of the launch: {name} appeared")
            elif kind == "validation":
                rows = [r for r in w.new_rows() if r["kind"] == "train" and r["step"] % VAL_EVERY == 0]
                if len(rows) >= nth:
                    armed.update(at=w.elapsed(), what=f"validation of step {rows[nth - 1]['step']} started")
            elif kind == "build" and w.building():
                armed.update(at=w.elapsed(), what="TFDS incomplete folder appeared")
            elif kind == "start":
                armed.update(at=0.0, what="launch")
            elif kind == "anywhere" and any(r["kind"] == "train" for r in w.new_rows()):
                armed.update(at=w.elapsed(), what="first step of this launch")
        if "at" in armed and w.elapsed() >= armed["at"] + delay:
            return f"{armed['what']} + {delay:.2f} s"
        return None

    return ready


def launch(cmd, *, workdir, data_dir, kill_when=None, timeout=900):
    """Runs ``cmd``; SIGKILLs it once ``kill_when(watch)`` returns a description. Returns a result dict."""
    watch = Watch(workdir, data_dir)
    child = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                             env=dict(os.environ, PYTHONUNBUFFERED="1"))
    lines: list[str] = []
    reader = threading.Thread(target=lambda: [lines.append(x) for x in child.stdout], daemon=True)
    reader.start()
    killed, in_save = None, None
    while child.poll() is None and watch.elapsed() < timeout:
        if kill_when is not None and (killed := kill_when(watch)):
            child.send_signal(signal.SIGKILL)
            in_save = watch.new_tmp()  # a save of this launch under way when the signal went out
            break
        time.sleep(0.01)
    if child.poll() is None and not killed:
        child.kill()
    child.wait()
    reader.join(timeout=60)
    resumed = next((x.split("resumed from ")[1].strip() for x in lines if "resumed from " in x), None)
    if resumed:
        start = f"resumed from step {pathlib.Path(resumed).name}"
    elif any("compile + first step" in x for x in lines):
        start = "started from scratch"
    else:
        start = "was killed before restoring"
    return {"code": child.returncode, "killed": killed, "at_s": watch.elapsed(), "lines": lines,
            "start": start, "in_save": in_save,
            "tmp_left": sorted(watch._tmp_names()), "building": watch.building()}


def saved_state(step_dir: pathlib.Path) -> dict[str, np.ndarray]:
    """Every array of a saved train state (read with orbax directly) and the data iterator state."""
    import jax
    import orbax.checkpoint as ocp

    tree = ocp.PyTreeCheckpointer().restore(step_dir / "state")
    out = {jax.tree_util.keystr(p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}
    out["data iterator"] = np.frombuffer((step_dir / "data" / "metadata").read_bytes(), np.uint8)
    return out


def compare(got_dir: pathlib.Path, want_dir: pathlib.Path) -> list[str]:
    if not (got_dir / "commit_success.txt").exists():
        return [f"{got_dir} missing"]
    got, want = saved_state(got_dir), saved_state(want_dir)
    if set(got) != set(want):
        return [f"different arrays: {sorted(set(got) ^ set(want))[:5]}"]
    return [k for k in want if got[k].shape != want[k].shape or not np.array_equal(got[k], want[k])]


def run_chain(chain: str, kinds: list[str], rng: random.Random, *, out: pathlib.Path, steps: int,
              cache_dir: pathlib.Path) -> dict:
    fresh_data = (lambda name: out / name) if chain == "build" else (lambda name: None)
    ref_dir, work = out / f"{chain}_reference", out / f"{chain}_killed"
    ref_cmd = train_command(ref_dir, chain=chain, steps=steps, cache_dir=cache_dir, data_dir=fresh_data("tfds_reference"))
    ref = launch(ref_cmd, workdir=ref_dir, data_dir=fresh_data("tfds_reference"))
    if ref["code"] != 0:
        raise SystemExit(f"{chain}: the uninterrupted run failed:\n{''.join(ref['lines'][-40:])}")
    print(f"[{chain}] uninterrupted reference: {steps} steps", flush=True)
    data_dir = fresh_data("tfds_killed")
    cmd = train_command(work, chain=chain, steps=steps, cache_dir=cache_dir, data_dir=data_dir)
    records, crashes, pending = [], 0, None
    for i, kind in enumerate(kinds):
        r = launch(cmd, workdir=work, data_dir=data_dir, kill_when=trigger(kind, rng))
        if pending is not None:
            pending["next start"] = r["start"]
        if r["code"] not in (0, -signal.SIGKILL):
            crashes += 1
            print(f"[{chain}] CRASH (exit {r['code']}) on the start after a kill:\n{''.join(r['lines'][-25:])}", flush=True)
        if r["killed"] is None:
            print(f"[{chain}] kill {i + 1} ({kind}): the run finished first (exit {r['code']})", flush=True)
            pending = None
            break
        where = (f"; left {', '.join(r['tmp_left'])}" if r["tmp_left"] else "") + ("; build unfinished" if r["building"] else "")
        pending = {"chain": chain, "kind": kind, "moment": r["killed"], "at_s": r["at_s"], "left": where,
                   "in_save": r["in_save"]}
        records.append(pending)
    final = launch(cmd, workdir=work, data_dir=data_dir)
    if pending is not None:
        pending["next start"] = final["start"]
    for rec in records:
        print(f"[{chain}] kill ({rec['kind']:10s}) at {rec['at_s']:5.1f} s: {rec['moment']}"
              f"{'; inside the save of ' + rec['in_save'] if rec['in_save'] else ''}{rec['left']} "
              f"-> the next start {rec['next start']}", flush=True)
    if final["code"] != 0:
        crashes += 1
        print(f"[{chain}] CRASH of the final run (exit {final['code']}):\n{''.join(final['lines'][-25:])}", flush=True)
    diff = compare(work / "checkpoints" / str(steps), ref_dir / "checkpoints" / str(steps))
    leftovers = sorted(p.name for p in (work / "checkpoints").glob("*orbax-checkpoint-tmp*"))
    if data_dir is not None:
        leftovers += sorted(p.name for p in data_dir.glob("lccnet_synthetic/*/incomplete.*"))
    print(f"[{chain}] {len(records)} kills, {crashes} crashed starts, final state vs uninterrupted: "
          + ("bit-identical" if not diff else f"DIFFERS in {diff[:5]}")
          + (f", leftovers {leftovers}" if leftovers else ", no leftovers"), flush=True)
    return {"records": records, "crashes": crashes, "identical": not diff, "leftovers": leftovers}


def _copy_as_after(source: pathlib.Path, target: pathlib.Path, step: int, *, only_that_step: bool = False) -> pathlib.Path:
    """``target``: a copy of the run ``source`` as it stood after ``step`` (later checkpoints left out;
    with ``only_that_step``, earlier ones too)."""
    shutil.rmtree(target, ignore_errors=True)
    shutil.copytree(source, target, ignore=lambda d, names: [
        n for n in names if pathlib.Path(d).name == "checkpoints" and n.isdigit()
        and (int(n) > step or (only_that_step and int(n) != step))])
    return target


def _damage(path: pathlib.Path, how: str) -> None:
    if how == "truncate":
        os.truncate(path, path.stat().st_size // 2)
    elif how == "zero":
        path.write_bytes(bytes(path.stat().st_size))
    else:
        path.unlink()


def _target(step_dir: pathlib.Path, which: str) -> pathlib.Path:
    if which == "array":
        files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and p.parent.name == "d"]
        return max(files, key=lambda p: p.stat().st_size)
    return step_dir / {"state metadata": "state/_METADATA", "meta": "meta/metadata", "data position": "data/metadata"}[which]


def _one_line_errors(lines: list[str]) -> list[str]:
    return [x.strip() for x in lines if x.startswith("train.py: error:")]


def disk_faults(out: pathlib.Path, *, steps: int, cache_dir: pathlib.Path) -> dict:
    """The faults on disk (module docstring); returns counts and a row per fault."""
    ref_dir = out / "disk_reference"
    cmd_for = lambda w: train_command(w, chain="random", steps=steps, cache_dir=cache_dir) + [  # noqa: E731
        "--config.train.keep_checkpoints=100"]
    ref = launch(cmd_for(ref_dir), workdir=ref_dir, data_dir=None)
    if ref["code"] != 0:
        raise SystemExit(f"disk: the uninterrupted run failed:\n{''.join(ref['lines'][-40:])}")
    final = ref_dir / "checkpoints" / str(steps)
    after = steps // 2 - (steps // 2) % CHECKPOINT_EVERY
    rows = []
    for which in ("array", "state metadata", "meta", "data position"):
        for how in ("truncate", "zero", "delete"):
            work = _copy_as_after(ref_dir, out / "disk_damaged", after)
            _damage(_target(work / "checkpoints" / str(after), which), how)
            r = launch(cmd_for(work), workdir=work, data_dir=None)
            warned = [x for x in r["lines"] if "is damaged" in x]
            exact = r["code"] == 0 and not compare(work / "checkpoints" / str(steps), final)
            kept = (work / "checkpoints" / ".damaged" / str(after)).is_dir()
            rows.append({"fault": f"{which} {how}", "warning lines": len(warned), "start": r["start"],
                         "resumed exactly": exact, "damaged step kept": kept})
    keep_two = lambda w: train_command(w, chain="random", steps=steps, cache_dir=cache_dir)  # noqa: E731
    rows.append(_full_disk(ref_dir, out, keep_two, after=after, final=final, steps=steps))
    rows.append(_bad_record(out, cache_dir))
    rows.append(_nan_record(out))
    for row in rows:
        print(f"[disk] {row['fault']:24s} " + ", ".join(f"{k} {v}" for k, v in row.items() if k != "fault"), flush=True)
    return {"rows": rows, "faults": len(rows),
            "resumed exactly": sum(bool(r.get("resumed exactly")) for r in rows if "resumed exactly" in r),
            "resumable": sum("resumed exactly" in r for r in rows),
            "data lost": sum(bool(r.get("data lost")) for r in rows)}


def _full_disk(ref_dir, out, cmd_for, *, after: int, final: pathlib.Path, steps: int) -> dict:
    mount = out / "small_disk"
    mount.mkdir(exist_ok=True)
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512m", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        return {"fault": "disk full", "skipped": done.stderr.decode().strip()[:120]}
    try:
        work = _copy_as_after(ref_dir, mount / "run", after, only_that_step=True)
        step_size = sum(p.stat().st_size for p in (work / "checkpoints" / str(after)).rglob("*") if p.is_file())
        filler = mount / "filler"
        filler.write_bytes(bytes(max(shutil.disk_usage(mount).free - step_size // 2, 0)))
        first = launch(cmd_for(work), workdir=work, data_dir=None)
        errors = _one_line_errors(first["lines"])
        readable = (work / "checkpoints" / str(after) / "commit_success.txt").exists() and not compare(
            work / "checkpoints" / str(after), ref_dir / "checkpoints" / str(after))
        filler.unlink()
        second = launch(cmd_for(work), workdir=work, data_dir=None)
        exact = second["code"] == 0 and not compare(work / "checkpoints" / str(steps), final)
        return {"fault": "disk full", "error lines": len(errors),
                "names the folder": bool(errors) and str(work / "checkpoints") in errors[0],
                "no space": bool(errors) and "No space left on device" in errors[0],
                "previous step readable": readable, "resumed exactly": exact, "data lost": not readable}
    finally:
        subprocess.run(["umount", str(mount)], capture_output=True)


def _bad_record(out: pathlib.Path, cache_dir: pathlib.Path) -> dict:
    data_dir, work = out / "bad_record_tfds", out / "bad_record_run"
    shutil.rmtree(work, ignore_errors=True)
    cmd = train_command(work, chain="build", steps=4, cache_dir=cache_dir, data_dir=data_dir)
    first = launch(cmd, workdir=work, data_dir=data_dir)  # builds the tiny dataset, trains 4 steps
    shard = next(data_dir.glob("lccnet_synthetic/tiny/*/lccnet_synthetic-train.array_record-*"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2: len(data) // 2 + 4096] = bytes(4096)
    shard.write_bytes(bytes(data))
    saved = sorted(p.name for p in (work / "checkpoints").iterdir() if p.name.isdigit())
    again = launch(train_command(work, chain="build", steps=12, cache_dir=cache_dir, data_dir=data_dir),
                   workdir=work, data_dir=data_dir)
    errors = _one_line_errors(again["lines"])
    kept = sorted(p.name for p in (work / "checkpoints").iterdir() if p.name.isdigit())
    return {"fault": "bad record", "first run": first["code"], "error lines": len(errors),
            "names the file": bool(errors) and str(shard) in errors[0],
            "traceback": any("Traceback" in x for x in again["lines"]), "data lost": not set(saved) <= set(kept)}


_NAN_CHILD = """
import json, pathlib, sys
import numpy as np
sys.path.insert(0, {repo!r})
from configs import smoke
from lccnet_jax.data.random_data import RandomFrames
from lccnet_jax.train import loop

class WithNan(RandomFrames):
    def __getitem__(self, index):
        record = super().__getitem__(index)
        if int(index) == 5:
            record["points_cam"] = record["points_cam"].copy()
            record["points_cam"][3] = np.nan
        return record

real = loop.open_sources
def open_sources(config):
    train, val = real(config)
    return WithNan(len(train), image_hw=tuple(config.data.canvas_hw), num_points=config.data.num_points,
                   seed=config.seed, name="random/train"), val
loop.open_sources = open_sources
c = smoke.get_config()
c.workdir, c.train.steps, c.train.progress_bar, c.val.every = {workdir!r}, 16, False, 0
loop.train_and_evaluate(c)
"""


def _nan_record(out: pathlib.Path) -> dict:
    work = out / "nan_record"
    shutil.rmtree(work, ignore_errors=True)
    r = subprocess.run([sys.executable, "-c", _NAN_CHILD.format(repo=str(REPO), workdir=str(work))], cwd=REPO,
                       capture_output=True, text=True, timeout=900)
    lines = (r.stdout + r.stderr).splitlines()
    skipped = [x for x in lines if "update skipped" in x]
    rows = [json.loads(x) for x in (work / "metrics.jsonl").read_text().splitlines()] if r.returncode == 0 else []
    counted = max((row.get("nonfinite_steps", 0) for row in rows if row["kind"] == "train"), default=0)
    return {"fault": "nan record", "run ended": r.returncode == 0, "skipped steps": len(skipped),
            "names record 5": bool(skipped) and "record(s) 5" in skipped[0], "counted": counted}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=24)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=40, help="steps of the random chain (the build chain: 8)")
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path("/tmp/lccnet_fault_injection"))
    parser.add_argument("--cache_dir", type=pathlib.Path, default=pathlib.Path("/tmp/lccnet_fault_injection_xla"))
    parser.add_argument("--no_disk", action="store_true", help="skip the faults on disk")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    kinds = rng.choices(list(WEIGHTS), weights=list(WEIGHTS.values()), k=args.kills)
    shutil.rmtree(args.out, ignore_errors=True)
    args.out.mkdir(parents=True)
    t0 = time.monotonic()
    results = [
        run_chain("random", [k for k in kinds if k != "build"], rng, out=args.out, steps=args.steps, cache_dir=args.cache_dir),
        run_chain("build", [k for k in kinds if k == "build"], rng, out=args.out, steps=8, cache_dir=args.cache_dir),
    ] if args.kills else []
    disk = None if args.no_disk else disk_faults(args.out, steps=args.steps, cache_dir=args.cache_dir)
    records = [rec for r in results for rec in r["records"]]
    by_kind = {k: sum(rec["kind"] == k for rec in records) for k in WEIGHTS}
    inside_save = sum(bool(rec["in_save"]) for rec in records)
    crashes = sum(r["crashes"] for r in results)
    identical = all(r["identical"] for r in results)
    print(f"\nsummary (seed {args.seed}): {len(records)} kills ({', '.join(f'{k} {n}' for k, n in by_kind.items())}); "
          f"{inside_save} inside a save of their launch; {crashes} crashed starts; final states "
          f"{'bit-identical to the uninterrupted runs' if identical else 'DIFFER'}; "
          f"{time.monotonic() - t0:.0f} s in all")
    disk_ok = True
    if disk is not None:
        disk_ok = disk["resumed exactly"] == disk["resumable"] and not disk["data lost"]
        print(f"disk faults: {disk['faults']} injected; {disk['resumed exactly']} of {disk['resumable']} resumable "
              f"runs resumed exactly; data lost in {disk['data lost']}")
    return 0 if identical and not crashes and disk_ok else 1


if __name__ == "__main__":
    sys.exit(main())
