"""What a checkpoint step must hold, checked before anything is read from it.

Why: orbax's rename makes a save atomic on a local disk, but a step can still be damaged afterwards
(a copy cut short, a disk error, a file truncated), and a crash leaves a half-written step under its
temporary name. Reading such a step fails deep inside tensorstore, or, where only the params are
read, could read part of it. So every step carries the list of its files and their sizes
(`geovla_files.json`), written into the temporary directory just before orbax renames it, so that the
list is part of the atomic save; a step is read only when every listed file is there at its size.
Steps written before the list existed are checked for the files every step must have.
"""

from __future__ import annotations

import json
import logging

import jax
from etils import epath

from geovla_jax.shared.errors import CheckpointError

log = logging.getLogger(__name__)
MANIFEST = "geovla_files.json"
TMP_MARK = ".orbax-checkpoint-tmp"     # orbax's name for a step being written
# Files every step of this package has, whatever version wrote it (the list is checked when present).
REQUIRED = ("state/_METADATA", "stats/metadata", "config/metadata")
UNLISTED = (MANIFEST, "_CHECKPOINT_METADATA")   # orbax rewrites its step metadata after the list is made


def file_sizes(step_dir) -> dict:
    """{path relative to step_dir: bytes} of every file under a step directory, the list excluded."""
    root = epath.Path(step_dir)
    out, todo = {}, [root]
    while todo:                      # a walk by listing (epath has no recursive glob for remote paths)
        for path in todo.pop().iterdir():
            if path.is_dir():
                todo.append(path)
            elif str(path.relative_to(root)) not in UNLISTED:
                out[str(path.relative_to(root))] = int(path.stat().length)
    return dict(sorted(out.items()))


def write_manifest(step_dir) -> None:
    """The list of `step_dir`'s files, written under a temporary name and renamed into place."""
    root = epath.Path(step_dir)
    tmp = root / f"{MANIFEST}.tmp"
    tmp.write_text(json.dumps({"version": 1, "files": file_sizes(root)}, indent=0))
    tmp.rename(root / MANIFEST)


def problems(step_dir) -> list[str]:
    """What is wrong with a step directory, one phrase per file at fault ([] = complete)."""
    root = epath.Path(step_dir)
    if not root.is_dir():
        return [f"{root} does not exist"]
    listed = root / MANIFEST
    if not listed.exists():
        return [f"{root / name} is missing" for name in REQUIRED if not (root / name).exists()]
    try:
        expected = json.loads(listed.read_text())["files"]
    except (ValueError, KeyError) as err:
        return [f"{listed} is unreadable ({err})"]
    found = file_sizes(root)
    out = []
    for name, size in expected.items():
        if name not in found:
            out.append(f"{root / name} is missing")
        elif found[name] != size:
            out.append(f"{root / name} is {found[name]} bytes, {size} when written (truncated or overwritten)")
    return out


def check_step(directory, step: int) -> None:
    """Raise CheckpointError naming every damaged file of step `step` in `directory`."""
    found = problems(epath.Path(directory) / str(step))
    if found:
        raise CheckpointError(f"checkpoint step {step} in {directory} is incomplete or damaged: "
                              + "; ".join(found[:5]) + (f"; and {len(found) - 5} more" if len(found) > 5 else ""))


def interrupted_saves(directory) -> list[str]:
    """Step directories a crash left under orbax's temporary name (never read; orbax replaces one when
    its step is saved again)."""
    root = epath.Path(directory)
    return sorted(str(p) for p in root.iterdir() if TMP_MARK in p.name) if root.is_dir() else []


def newest_complete(directory, steps) -> tuple[int | None, list]:
    """(the newest of `steps` whose directory is complete or None, [(newer step, its problems)]),
    with a warning naming each half-written or damaged step passed over and where it fell back to."""
    rejected = []
    chosen = None
    for step in sorted(steps, reverse=True):
        found = problems(epath.Path(directory) / str(step))
        if not found:
            chosen = step
            break
        rejected.append((step, found))
    fallback = "nothing" if chosen is None else f"step {chosen}"
    for path in interrupted_saves(directory):
        log.warning("%s is a checkpoint whose save was interrupted (a crash, a full disk or SIGKILL while "
                    "writing): not read; the newest complete step is %s", path, fallback)
    for step, found in rejected:
        log.warning("checkpoint step %d in %s is incomplete or damaged (%s): falling back to %s", step, directory,
                    "; ".join(found[:3]), fallback)
    return chosen, rejected


def shape_mismatches(step_dir, target, prefix: str = "") -> list[str]:
    """Leaves of `target` (a tree of arrays or ShapeDtypeStructs, keyed like the saved state under
    `prefix`, e.g. 'params/') whose saved shape differs or that the step's state lacks, one phrase each."""
    import orbax.checkpoint as ocp

    metadata = ocp.StandardCheckpointHandler().metadata(epath.Path(step_dir) / "state")
    saved = {_name(p): tuple(v.shape) for p, v in jax.tree_util.tree_leaves_with_path(metadata)
             if hasattr(v, "shape")}
    out = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(target):
        key = prefix + _name(path)
        if key not in saved:
            out.append(f"{key} is not in the checkpoint")
        elif saved[key] != tuple(leaf.shape):
            out.append(f"{key}: saved {saved[key]}, the config builds {tuple(leaf.shape)}")
    return out


def _name(path) -> str:
    """'params/vlm/...' of a tree path, the same for dict keys and dataclass fields."""
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)
