"""Reliability figures of merit: bad inputs → clean errors; injected faults → survived; samples lost.

    python -m scripts.reliability_report [--json reliability.json] [--no-faults] [--no-subprocess]

(from the repository root: the shared cases are the test package's `tests.reliability_cases`).

- **Bad inputs**: every case of tests/reliability_cases.py through the in-process CLI
  (`jaxfin._cli.main`), plus (unless --no-subprocess) a few through `python -m jaxfin`. A clean
  error is exit 2, exactly one line on stderr naming the parameter and the value, no traceback.
- **Faults** (unless --no-faults): a small `jaxfin sweep` is SIGKILLed at a chunk boundary,
  mid-chunk (from outside), with a chunk's and the manifest's and a final file's temporary
  written but not renamed; a chunk file is corrupted; the output directory is read-only or
  already in use. A fault is survived when the command refuses cleanly (exit 2) or `--resume`
  finishes with files byte-identical to an uninterrupted run.
- **Finished samples lost**: samples in valid chunks just after a kill that are missing from
  (or differ in) the resumed result; must be 0.

Exit status 0 when every bad input got a clean error, every fault was survived and nothing was lost.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if not __package__:  # run as a file: the repository root, and so `tests`, is not importable
    sys.exit("run this from the repository root as: python -m scripts.reliability_report [options]")

from tests import reliability_cases as rc  # noqa: E402


def bad_inputs(subproc: bool) -> dict:
    tried = clean = 0
    failures = []
    with tempfile.TemporaryDirectory() as d:
        for i, case in enumerate(rc.BAD_INPUTS):
            folder = Path(d) / f"c{i}"
            folder.mkdir()
            code, err = rc.run_main(rc.argv_for(case, folder))
            ok, why = rc.clean_error(code, err, case[4])
            tried += 1
            clean += ok
            if not ok:
                failures.append(f"{case[0]}: {why}")
        if subproc:
            for name in ("n_save<2", "toml syntax", "--chunk-size -1", "unknown table"):
                case = next(c for c in rc.BAD_INPUTS if c[0] == name)
                folder = Path(d) / f"s{name}"
                folder.mkdir()
                p = subprocess.run([sys.executable, "-m", "jaxfin", *rc.argv_for(case, folder)], capture_output=True,
                                   text=True, timeout=600, env=rc._env())
                ok, why = rc.clean_error(p.returncode, p.stderr, case[4])
                tried += 1
                clean += ok
                if not ok:
                    failures.append(f"{name} (subprocess): {why}")
    return {"bad_inputs_tried": tried, "clean_errors": clean, "bad_input_failures": failures}


def faults() -> dict:
    import numpy as np

    from jaxfin._study.chunks import read_chunk

    injected = survived = lost = 0
    log = []
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        cfg = d / "sweep.toml"
        cfg.write_text(rc.FAULT_SWEEP_TOML)
        ref = d / "ref"
        code, err = rc.run_main(rc.fault_argv(cfg, ref))
        if code != 0:
            raise SystemExit(f"the uninterrupted reference sweep failed: {err}")

        def chunk_arrays(out):
            m = json.loads((out / "manifest.json").read_text())
            n, c = m["n_samples"], m["chunk_size"]
            got = {}
            for k in range(m["n_chunks"]):
                idx = np.arange(k * c, min((k + 1) * c, n))
                exp = np.concatenate([[-1], idx]) if k == 0 else idx
                a = read_chunk(out / "chunks" / f"chunk_{k:06d}.bin", m["config_hash"], exp)
                if a is not None:
                    got[k] = a
            return got

        def resume_check(name, out, kill_rc):
            nonlocal survived, lost
            before = chunk_arrays(out) if (out / "manifest.json").exists() else {}
            code, err = rc.run_main(rc.fault_argv(cfg, out, resume=True))
            after = chunk_arrays(out) if code == 0 else {}
            n_lost = 0
            for k, a in before.items():  # every finished sample must survive, bit for bit
                b = after.get(k)
                if b is None or any(not np.array_equal(a[f], b[f], equal_nan=True) for f in a):
                    n_lost += a["index"].size - (k == 0)
            lost += n_lost
            diff = rc.same_files(ref, out) if code == 0 else list(rc.SWEEP_FILES)
            ok = code == 0 and not diff and n_lost == 0
            survived += ok
            log.append(f"{name}: killed rc={kill_rc}, {sum(a['index'].size - (k == 0) for k, a in before.items())} "
                       f"finished samples on disk; resume rc={code}, differing files {diff}, lost {n_lost}"
                       + ("" if code == 0 else f"; {err.strip()}"))

        kills = [
            ("kill -9 at chunk boundary (after chunk 0)", "after_chunk", "chunk_000000.bin"),
            ("kill -9 at chunk boundary (after chunk 3)", "after_chunk", "chunk_000003.bin"),
            ("kill -9 before rename of manifest.json", "before_rename", "manifest.json"),
            ("kill -9 before rename of chunk 2", "before_rename", "chunk_000002.bin"),
            ("kill -9 before rename of samples.csv", "before_rename", "samples.csv"),
            ("kill -9 before rename of histograms.png", "before_rename", "histograms.png"),
        ]
        for i, (name, mode, target) in enumerate(kills):
            out = d / f"k{i}"
            injected += 1
            resume_check(name, out, rc.kill_inside(mode, target, rc.fault_argv(cfg, out)))
        for i, (after, delay) in enumerate([("chunk_000000.bin", 0.0), ("chunk_000001.bin", 0.2), ("chunk_000003.bin", 0.05)]):
            out = d / f"x{i}"
            injected += 1
            resume_check(f"kill -9 from outside {delay} s after {after} appeared", out,
                         rc.kill_from_outside(rc.fault_argv(cfg, out), out, after=after, delay=delay))

        # Corruption of finished chunks: a flipped byte, a truncation, an empty file, a foreign chunk.
        for name, damage in [
            ("flipped byte in chunk 1", lambda p: p.write_bytes(p.read_bytes()[:-7] + bytes([p.read_bytes()[-7] ^ 1]) + p.read_bytes()[-6:])),
            ("truncated chunk 2", lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])),
            ("empty chunk 3", lambda p: p.write_bytes(b"")),
            ("chunk 4 replaced by chunk 0", lambda p: p.write_bytes((p.parent / "chunk_000000.bin").read_bytes())),
        ]:
            out = d / f"corrupt{injected}"
            code, err = rc.run_main(rc.fault_argv(cfg, out))
            k = int(name.split("chunk ")[1][0])
            path = out / "chunks" / f"chunk_{k:06d}.bin"
            damage(path)
            (out / "samples.csv").unlink()
            injected += 1
            code, err = rc.run_main(rc.fault_argv(cfg, out, resume=True))
            diff = rc.same_files(ref, out) if code == 0 else list(rc.SWEEP_FILES)
            ok = code == 0 and not diff
            survived += ok
            log.append(f"{name}: resume rc={code}, differing files {diff}")

        # Refusals: an output directory in use, one that cannot be written.
        busy = d / "busy"
        busy.mkdir()
        (busy / "notes.txt").write_text("mine")
        targets = [("existing output directory without --force/--resume", busy)]
        ro = rc.unwritable_dir(d)
        if ro is not None:
            targets.append(("read-only output directory", ro / "sw"))
        for name, out in targets:
            injected += 1
            code, err = rc.run_main(rc.fault_argv(cfg, out))
            ok = code == 2 and len(err.strip().splitlines()) == 1 and (busy / "notes.txt").read_text() == "mine"
            survived += ok
            log.append(f"{name}: rc={code}, {err.strip()}")
    return {"faults_injected": injected, "faults_survived": survived, "finished_samples_lost": lost, "fault_log": log}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", default="reliability.json", help="where to write the figures (default reliability.json)")
    ap.add_argument("--no-faults", action="store_true", help="skip fault injection (bad inputs only; seconds)")
    ap.add_argument("--no-subprocess", action="store_true", help="bad inputs in-process only")
    a = ap.parse_args(argv)
    if hasattr(sys.stdout, "reconfigure"):
        sys.stdout.reconfigure(line_buffering=True)
    t0 = time.perf_counter()
    r = bad_inputs(subproc=not (a.no_subprocess or a.no_faults))
    if a.no_faults:
        r.update(faults_injected=0, faults_survived=0, finished_samples_lost=0, fault_log=[])
    else:
        r.update(faults())
    r["elapsed_s"] = round(time.perf_counter() - t0, 1)
    print(f"bad inputs tried:        {r['bad_inputs_tried']}")
    print(f"  clean errors:          {r['clean_errors']} (exit 2, one line naming the parameter and value)")
    for f in r["bad_input_failures"]:
        print(f"  NOT CLEAN: {f}")
    print(f"faults injected:         {r['faults_injected']}")
    print(f"  survived:              {r['faults_survived']}")
    for line in r["fault_log"]:
        print(f"  - {line}")
    print(f"finished samples lost:   {r['finished_samples_lost']} (must be 0)")
    Path(a.json).write_text(json.dumps(r, indent=2) + "\n")
    print(f"wrote {a.json} ({r['elapsed_s']} s)")
    good = (r["clean_errors"] == r["bad_inputs_tried"] and r["faults_survived"] == r["faults_injected"]
            and r["finished_samples_lost"] == 0)
    return 0 if good else 1


if __name__ == "__main__":
    sys.exit(main())
