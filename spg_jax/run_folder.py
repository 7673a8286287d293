"""The output folder of a run: claimed before any work is done, made traceable, and able to
resume an interrupted run.

A run folder holds (besides the outputs ``runner.run`` writes):

* ``run.json``: the provenance: command line, spg-jax / JAX / jaxlib / NumPy / Python versions,
  the device, start and end times (UTC, ISO 8601), status, and the times of every resumption;
* ``scene.toml``: the resolved scene (preset and ``--set`` applied, mesh paths absolute), which
  ``spg-jax run scene.toml`` runs as is;
* ``checkpoint.npz``: the state at a chunk boundary (arrays and, under ``meta``, the JSON of the
  host loop and the capacities, in one file replaced whole), written every
  ``output.checkpoint_chunks`` chunks and when a run is interrupted; removed when the run ends
  (completed or failed).

``claim`` decides what may happen to an existing folder: a new run refuses a non-empty one,
``overwrite`` clears a folder that holds an earlier spg-jax run (and refuses any other), ``resume``
needs a checkpoint. Every mode checks that the folder can be written before anything is computed.
"""
from __future__ import annotations

import datetime
import json
import os
import platform
import shutil
import sys
import uuid
from pathlib import Path

import numpy as np

from .output import replace_atomically, write_summary

PROVENANCE_NAME = "run.json"
SCENE_NAME = "scene.toml"
CHECKPOINT_NAME = "checkpoint.npz"
MODES = ("new", "overwrite", "resume")
# the inputs a run folder may hold before its run: the scene and mesh `spg-jax run DECK.k`
# imported from an LS-DYNA deck (the run's scene.toml names that mesh)
IMPORTED_NAME = "imported"


class RunFolderError(RuntimeError):
    """An output folder that cannot be used as asked (not empty, not writable, nothing to resume)."""


def claim(out: str | Path, mode: str = "new", create: bool = True) -> Path:
    """Make ``out`` ready for a run in ``mode`` (``MODES``) and check that it can be written.

    new: ``out`` must not exist or be an empty folder; overwrite: an earlier run's folder (with
    ``run.json``) is emptied, an empty or missing one created, any other folder refused; resume:
    ``out`` must hold a checkpoint. create=False only checks (nothing is created or cleared), so
    that a command can refuse an unusable folder before its set-up and still leave nothing
    behind when the set-up fails. Raises RunFolderError naming the folder and what to do.
    """
    if mode not in MODES:
        raise ValueError(f"mode = {mode!r}; allowed: {MODES}")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"output folder {str(out)!r} exists and is not a folder")
    held = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if mode == "new" and [h for h in held if h != IMPORTED_NAME]:
        raise RunFolderError(
            f"output folder {str(out)!r} is not empty ({_listing(held)}): use --overwrite to clear an "
            f"earlier run there, --resume to continue an interrupted one, or another --out")
    if mode == "overwrite" and held:
        if PROVENANCE_NAME not in held and held != [IMPORTED_NAME]:
            raise RunFolderError(
                f"output folder {str(out)!r} holds {_listing(held)} but no {PROVENANCE_NAME}: it is not an "
                f"spg-jax run folder, so --overwrite does not clear it; remove it yourself or choose another --out")
        _check_writable(out)
        for p in out.iterdir() if create else ():
            shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
    if mode == "resume":
        if not (out / CHECKPOINT_NAME).is_file():
            status = read_provenance(out).get("status") if (out / PROVENANCE_NAME).is_file() else None
            why = f"its run ended with status {status!r}" if status else "it holds no interrupted spg-jax run"
            raise RunFolderError(f"cannot resume {str(out)!r}: no {CHECKPOINT_NAME} there ({why})")
        if not (out / SCENE_NAME).is_file():
            raise RunFolderError(f"cannot resume {str(out)!r}: its {SCENE_NAME} is missing")
    if not create:
        if out.is_dir():
            _check_writable(out)
        else:
            parent = next(p for p in out.absolute().parents if p.exists())
            if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
                raise RunFolderError(f"cannot create output folder {str(out)!r}: {str(parent)!r} is not a writable folder")
        return out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunFolderError(f"cannot create output folder {str(out)!r}: {e.strerror}") from None
    _check_writable(out)
    return out


def _listing(names: list) -> str:
    return ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")


def _check_writable(out: Path) -> None:
    probe = out / f".spg-jax-write-test-{uuid.uuid4().hex}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise RunFolderError(f"output folder {str(out)!r} is not writable: {e.strerror}") from None


def now() -> str:
    """The current time, UTC, ISO 8601 to the second."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def versions() -> dict:
    """Versions of spg-jax and of what it runs on."""
    import jax
    import jaxlib

    from . import __version__

    return {"spg_jax": __version__, "jax": jax.__version__, "jaxlib": jaxlib.__version__,
            "numpy": np.__version__, "python": platform.python_version(), "platform": platform.platform()}


def read_provenance(out: Path) -> dict:
    """The ``run.json`` of a run folder ({} when there is none)."""
    path = Path(out) / PROVENANCE_NAME
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else {}


def start_provenance(out: Path, device: str, command: list | None, resumed: bool) -> dict:
    """Write ``run.json`` for a run that starts now (status ``running``); a resumed run keeps its
    first start time and adds this one to ``resumed_at``. Returns the record."""
    record = read_provenance(out) if resumed else {}
    started = now()
    record.update({
        "command": list(sys.argv if command is None else command) if not resumed else record.get("command"),
        "versions": versions(),
        "device": device,
        "started": record.get("started", started),
        "finished": None,
        "status": "running",
    })
    if resumed:
        record["resumed_at"] = record.get("resumed_at", []) + [started]
        record["resume_command"] = list(sys.argv if command is None else command)
    write_summary(out / PROVENANCE_NAME, record)
    return record


def finish_provenance(out: Path, record: dict, status: str) -> None:
    """Record the end of a run in ``run.json``."""
    record.update(finished=now(), status=status)
    write_summary(out / PROVENANCE_NAME, record)


def resolved_toml(scene: dict) -> str:
    """A validated scene as TOML text that loads back to the same scene (its presets are
    applied already, so its own preset table is left out)."""
    import tomli_w

    resolved = {k: v for k, v in scene.items() if k != "preset"}
    return tomli_w.dumps(_toml_ready(resolved))


def write_scene(out: Path, scene: dict) -> Path:
    """``scene.toml``: the resolved scene of a run (``resolved_toml``)."""
    header = ("# The resolved scene of this run (preset and --set overrides applied); "
              "`spg-jax run scene.toml` runs it as is.\n")
    path = out / SCENE_NAME
    path.write_text(header + resolved_toml(scene), encoding="utf-8")
    return path


def _toml_ready(value):
    """Scene values as TOML accepts them (tuples as lists)."""
    if isinstance(value, dict):
        return {k: _toml_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_toml_ready(v) for v in value]
    return value


def save_checkpoint(out: Path, arrays: dict, meta: dict) -> None:
    """Write a checkpoint: ``arrays`` (name -> array, bit-exact in .npz) and ``meta`` (JSON, in
    the same file under ``meta``), replaced whole, so an interruption while writing keeps the
    previous checkpoint and the two parts never disagree."""
    replace_atomically(out / CHECKPOINT_NAME, lambda f: np.savez(f, **arrays, meta=np.array(json.dumps(meta))))


def load_checkpoint(out: Path) -> tuple[dict, dict]:
    """(arrays, meta) of the checkpoint in ``out``."""
    with np.load(Path(out) / CHECKPOINT_NAME) as data:
        arrays = {k: data[k] for k in data.files if k != "meta"}
        meta = json.loads(str(data["meta"]))
    return arrays, meta


def remove_checkpoint(out: Path) -> None:
    (Path(out) / CHECKPOINT_NAME).unlink(missing_ok=True)
