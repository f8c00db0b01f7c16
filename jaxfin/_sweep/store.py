"""The sweep's output directory: chunks, manifest, resume, configuration hash.

A chunk file (`jaxfin._study.chunks`) is `_MAGIC`, the SHA-256 of its payload (hex), a newline, then the payload: a
deterministic .npz of the chunk's arrays plus the config hash (`jaxfin._io.npz_bytes`),
written atomically (`jaxfin._io.atomic_write_bytes`). `jaxfin._study.points.run_points` uses the same
format for its resumable chunks.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import jax
import numpy as np

from .. import _distributed as _dist
from .._io import (
    JOB_MARKER,
    atomic_write_bytes,
    ensure_writable_dir,
    json_bytes,
    npz_bytes,
    read_job_marker,
    write_json,
)
from .._study.chunks import FORMAT, chunk_indices, chunk_path, read_chunk
from .._version import __version__

FINAL_FILES = ("samples.csv", "samples.parquet", "summary.json", "envelope.png", "histograms.png", "trajectories.npz")
DEFAULT_CHUNK_SIZE = 256


def _config_difference(old: dict, new: dict) -> str:
    """Which settings differ between two manifests' `config` dicts, in words."""
    diffs = []
    for key in ("seed", "n_samples", "batch_size", "n_traj", "solver", "jaxfin", "metrics"):
        if old.get(key) != new.get(key):
            diffs.append(f"{key} {old.get(key)!r} → {new.get(key)!r}")
    if old.get("uncertain") != new.get("uncertain"):
        a, b = old.get("uncertain") or {}, new.get("uncertain") or {}
        names = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k)) if isinstance(a, dict) and isinstance(b, dict) else []
        diffs.append("[uncertain] " + (", ".join(names) if names else "table"))
    sa, sb = old.get("scenario") or {}, new.get("scenario") or {}
    keys = sorted(
        f"{t}.{k}"
        for t in set(sa) | set(sb)
        for k in set(sa.get(t) or {}) | set(sb.get(t) or {})
        if (sa.get(t) or {}).get(k) != (sb.get(t) or {}).get(k)
    )
    if keys:
        diffs.append("scenario " + ", ".join(keys[:6]) + (" …" if len(keys) > 6 else ""))
    elif old.get("scenario_leaves_sha256") != new.get("scenario_leaves_sha256"):
        diffs.append("scenario (an array value)")
    return "; ".join(diffs) if diffs else "the configuration hash differs (another jaxfin version?)"


# ---------------------------------------------------------------------------------------
# The output directory.


def _remove_stale_temporaries(out: Path) -> None:
    """Temporary files of writes that a kill interrupted (never renamed into place)."""
    ours = (*FINAL_FILES, "manifest.json")
    for folder, names in ((out, ours), (out / "chunks", None)):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            n = p.name
            if n.startswith(".") and n.endswith(".tmp") and (
                names is None and n.startswith(".chunk_") or names is not None and any(n.startswith(f".{f}.") for f in names)
            ):
                try:
                    p.unlink()
                except OSError:
                    pass


def _read_manifest(out: Path) -> dict | None:
    """The manifest of the sweep in `out`, or None (read-only)."""
    try:
        return json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


def _prepare_out(out: Path, *, resume: bool, force: bool) -> dict | None:
    """Check the output directory's state. Returns the old manifest when resuming."""
    if resume and force:
        raise ValueError("--resume and --force exclude each other: resume keeps the finished chunks, force deletes them")
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output path {str(out)!r} exists and is not a directory")
    entries = [p for p in out.iterdir() if p.name != JOB_MARKER] if out.exists() else []
    manifest_path = out / "manifest.json"
    if resume:
        if not manifest_path.exists():
            # A kill before the manifest's rename leaves only an empty chunks/ (and temporaries):
            # nothing finished, so resuming is starting afresh.
            _remove_stale_temporaries(out)
            chunks_dir = out / "chunks"
            entries = [p for p in entries if p.exists() and not (p == chunks_dir and p.is_dir() and not any(p.iterdir()))]
            if entries:
                raise FileExistsError(
                    f"output directory {str(out)!r} holds no sweep manifest, so there is nothing to resume; "
                    "use --force to overwrite it or choose another --out"
                )
            return None
        _remove_stale_temporaries(out)
        try:
            return json.loads(manifest_path.read_text())
        except (OSError, ValueError) as e:
            raise ValueError(f"cannot resume: {str(manifest_path)!r} is unreadable ({e}); use --force to start over") from None
    if entries and not force:
        made = read_job_marker(out)
        if made and made.get("command") != "sweep":
            held = f"it holds the outputs of `jaxfin {made.get('command')}`; choose another --out, or "
        elif not manifest_path.exists():
            held = "it holds files that are not a sweep's; choose another --out, or "
        else:
            held = ""
        raise FileExistsError(
            f"output directory {str(out)!r} is not empty: {held}pass --resume to continue the sweep in it "
            "or --force to overwrite it"
        )
    _remove_stale_temporaries(out)
    if force:
        # Delete only what a sweep writes there.
        chunks = out / "chunks"
        if chunks.is_dir():
            for p in chunks.iterdir():
                if p.name.startswith("chunk_") or p.name.startswith(".chunk_"):
                    p.unlink()
        for name in (*FINAL_FILES, "manifest.json"):
            if (out / name).exists():
                (out / name).unlink()
    return None


def _open_out(out: Path | None, old: dict | None, *, chunk_size, n_samples, config_hash, config_dict, seed, batch_size,
              n_traj, job_config):
    """Process 0's side of the output directory (`old`: the manifest being resumed, from
    `_prepare_out`): check it, write the marker and manifest of a new sweep, read the finished
    chunks of a resumed one. **Returns** `(chunk_size, {k: arrays} of the good finished
    chunks, number of corrupt/partial chunk files to recompute)`."""
    if out is None:
        return (DEFAULT_CHUNK_SIZE if chunk_size is None else chunk_size), {}, 0
    if old is not None:
        if old.get("config_hash") != config_hash:
            diff = _config_difference(old.get("config") or {}, config_dict)
            made = read_job_marker(out)
            by = f" (it was made by `jaxfin sweep --config {made['config']}`)" if made and made.get("config") else ""
            raise ValueError(
                f"cannot resume in {str(out)!r}: it holds a sweep of a different configuration{by}: {diff}; "
                "use --force to overwrite it or choose another --out"
            )
        chunk_size = int(old["chunk_size"])
    ensure_writable_dir(out)
    ensure_writable_dir(out / "chunks")
    chunk_size = DEFAULT_CHUNK_SIZE if chunk_size is None else chunk_size
    n_chunks = -(-n_samples // chunk_size)
    if old is None:
        manifest = {
            "format": FORMAT,
            "config_hash": config_hash,
            "seed": seed,
            "n_samples": n_samples,
            "chunk_size": chunk_size,
            "n_chunks": n_chunks,
            "batch_size": batch_size,
            "n_traj": n_traj,
            "config": config_dict,
        }
        write_json(out / JOB_MARKER, {"command": "sweep", "config": job_config, "jaxfin": __version__})
        atomic_write_bytes(out / "manifest.json", json_bytes(manifest, sort_keys=True))
        return chunk_size, {}, 0
    reused, n_bad = {}, 0
    for k in range(n_chunks):
        path = chunk_path(out, k)
        arrays = read_chunk(path, config_hash, chunk_indices(k, chunk_size, n_samples))
        if arrays is not None:
            reused[k] = {}  # verified; its arrays are read again when the final files stream over it
        elif path.exists():
            n_bad += 1
        del arrays
    return chunk_size, reused, n_bad


def _share_plan(chunk_size, reused: dict, n_recomputed: int, error: BaseException | None, config_hash: str):
    """Process 0's plan (or its error) on every process: `(chunk_size, reused, n_recomputed,
    error message or None)`. A process whose sweep differs from process 0's gets an error."""
    data = None
    if _dist.is_writer():
        plan = {"chunk_size": chunk_size, "reused": sorted(reused), "recomputed": n_recomputed,
                "config_hash": config_hash, "error": None if error is None else " ".join(str(error).split())}
        arrays = {f"{k}/{name}": v for k, a in reused.items() for name, v in a.items()}
        data = npz_bytes({"plan": np.asarray(json.dumps(plan)), **arrays})
    with np.load(io.BytesIO(_dist.broadcast_bytes(data)), allow_pickle=False) as z:
        plan = json.loads(str(z["plan"].reshape(-1)[0]))
        out: dict[int, dict] = {k: {} for k in plan["reused"]}
        for key in z.files:
            if key != "plan":
                k, name = key.split("/", 1)
                out[int(k)][name] = z[key]
    if plan["error"] is None and plan["config_hash"] != config_hash:
        raise ValueError(
            f"process {jax.process_index()} runs a different sweep than process 0 (config hash {config_hash[:12]}… ≠ "
            f"{plan['config_hash'][:12]}…): start every process with the same command and files"
        )
    return plan["chunk_size"], out, plan["recomputed"], plan["error"]
