"""Episodes held in host memory -> contract batches, without TensorFlow.

Why: the accelerator hosts cannot run TensorFlow, and an ablation study trains many small policies on
demonstrations the MJX expert just produced. This source reads the same episode layout the RLDS
writer takes (`{"steps": {"observation": {...}, "action": [L, 7], "language_instruction": str}}`),
resolves roles through the same `config.data.features` paths as `rlds.RLDSSource`, and yields the
tf.data pipeline's batch form (batch.py) through the same transforms (geovla_jax/shared/transforms.py: resize,
depth sampling, rotation, action chunks; data/normalization.py): the same batches, prompts and
statistics. Sampling differs on purpose: each epoch is a seeded permutation of all frames
(a perfect shuffle instead of a block shuffle), and each process takes its rows of the global batch,
so shares are balanced whatever the episode lengths. The order is a pure function of (seed, step):
`batches(start_step=N)` yields what an uninterrupted run yields from step N on, in O(1).

Episodes are saved as one `.npz` (no pickle: strings are unicode arrays) so a study can resume
without regenerating its data.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np

from geovla_jax.shared import transforms
from geovla_jax.data import dataset_statistics, normalization, rlds
from geovla_jax.data.rlds import DatasetError
from geovla_jax.data.tokenizer import config_tokenizer

NUMERIC_ROLES = ("image", "depth", "intrinsics", "extrinsics", "ee_pos", "ee_rot", "action")
SAMPLER = "in-memory/epoch-permutation/v1"


def _lookup(episode, spec: str, where: str):
    parts, start, stop = rlds.parse_path(spec)
    value = episode
    for i, part in enumerate(parts):
        if not isinstance(value, Mapping) or part not in value:
            have = sorted(value) if isinstance(value, Mapping) else type(value).__name__
            raise DatasetError(f"{where}: no feature {'/'.join(parts[:i + 1])!r} (from data.features path "
                               f"{spec!r}); found {have}")
        value = value[part]
    return value, parts, start, stop


def _column(episode, spec: str, length: int, where: str, *, text: bool = False) -> np.ndarray:
    """One role of one episode as an array [length, ...]; per-episode values are broadcast."""
    value, parts, start, stop = _lookup(episode, spec, where)
    if text:
        value = np.asarray(value.decode() if isinstance(value, bytes) else value)
        value = value.astype(str)
        return np.broadcast_to(value, (length,)) if value.ndim == 0 else value
    value = np.asarray(value)
    if start is not None or stop is not None:
        value = value[..., start:stop]
    per_step = parts[0] == "steps" and value.ndim >= 1 and value.shape[0] == length
    if not per_step:
        value = np.broadcast_to(value[None], (length,) + value.shape)
    return value


class EpisodeSource:
    """All frames of a list of episodes as flat arrays, with batches drawn like the trainer wants them."""

    def __init__(self, episodes, config, name: str = "in_memory"):
        self.config, self.name = config, name
        d, m = config.data, config.model
        f = d.features
        columns = {k: [] for k in NUMERIC_ROLES + ("instruction", "state")}
        starts, lengths = [], []
        total = 0
        for e, episode in enumerate(episodes):
            where = f"episode {e} of {name!r}"
            action, _, _, _ = _lookup(episode, f.action, where)
            if np.ndim(action) != 2 or np.shape(action)[1] != m.action_dim:
                raise DatasetError(f"{where}: feature {f.action!r} has shape {np.shape(action)[1:]} per step, "
                                   f"expected ({m.action_dim},)")
            length = int(np.shape(action)[0])
            if length == 0:
                continue
            for role in NUMERIC_ROLES:
                columns[role].append(_column(episode, f[role], length, where))
            columns["instruction"].append(_column(episode, f.instruction, length, where, text=True))
            if f.model_state:
                columns["state"].append(np.concatenate(
                    [_column(episode, p, length, where).reshape(length, -1) for p in f.model_state], -1))
            starts.append(total)
            lengths.append(length)
            total += length
        if not total:
            raise DatasetError(f"{name!r}: no episodes with steps")
        cat = lambda role: np.concatenate(columns[role])  # noqa: E731
        self.action = cat("action").astype(np.float32)
        self.image = cat("image")
        if self.image.ndim != 4 or self.image.shape[-1] != 3 or self.image.dtype != np.uint8:
            raise DatasetError(f"{name!r}: feature {f.image!r} must be uint8 [H, W, 3] per step, got "
                               f"{self.image.dtype} {self.image.shape[1:]}")
        self.depth = transforms.decode_depth(cat("depth"), d.depth_scale, batched=True, xp=np)
        self.intrinsics = cat("intrinsics").astype(np.float32).reshape(total, 3, 3)
        self.extrinsics = cat("extrinsics").astype(np.float32).reshape(total, 4, 4)
        self.ee_pos = cat("ee_pos").astype(np.float32).reshape(total, 3)
        self.ee_rot = cat("ee_rot").astype(np.float32).reshape(total, 3)     # in the layout's ee_rot_format
        self.instruction = cat("instruction")
        self.state = cat("state").astype(np.float32) if f.model_state else None
        if self.state is not None and self.state.shape[1] != m.state_dim:
            raise DatasetError(f"{name!r}: data.features.model_state gives {self.state.shape[1]} dims, "
                               f"model.state_dim is {m.state_dim}")
        self.starts, self.lengths = np.asarray(starts), np.asarray(lengths)
        self.episode_of = np.repeat(np.arange(len(lengths)), lengths)
        self.step_of = np.arange(total) - self.starts[self.episode_of]
        self.tokenizer = config_tokenizer(config)
        self._stats, self._perm = None, None

    def __len__(self):
        return len(self.action)

    def statistics(self) -> dict:
        """{name: statistics}, the JSON `dataset_statistics.load_or_compute_statistics` would write for these
        frames."""
        if self._stats is None:
            self._stats = dataset_statistics.statistics_from_columns(
                self.action, self.state, num_episodes=len(self.lengths), name=self.name, config=self.config)
            self._stats["fingerprint"] = self.fingerprint()
        return {self.name: self._stats}

    def fingerprint(self) -> str:
        """Content identity of these episodes (their lengths and actions), as the RLDS caches record one."""
        h = hashlib.sha256(np.asarray(self.lengths, np.int64).tobytes())
        h.update(np.ascontiguousarray(self.action).tobytes())
        return h.hexdigest()[:20]

    def batch(self, frames, with_frame_ids: bool = False) -> dict:
        """The batch form (batch.py) of the given frame indices, by the tf.data pipeline's transforms."""
        frames = np.asarray(frames)
        m, stats = self.config.model, self.statistics()[self.name]
        episode, step = self.episode_of[frames], self.step_of[frames]
        index, action_mask = transforms.action_chunk(step, self.lengths[episode], m.chunk, xp=np)
        chunk = self.action[self.starts[episode][:, None] + index]
        ids, mask = self.tokenizer.encode_batch(list(self.instruction[frames]), m.vlm.max_text_len)
        out = transforms.raw_inputs(self.config, self.image[frames], self.depth[frames], self.intrinsics[frames],
                                    self.extrinsics[frames], self.ee_pos[frames], self.ee_rot[frames],
                                    ee_rot_format=self.config.data.features.ee_rot_format, xp=np)
        out.update(input_ids=ids, attention_mask=mask,
                   actions=normalization.normalize_actions(chunk, stats).astype(np.float32),
                   action_mask=action_mask, has_points=np.ones(len(frames), np.bool_))
        if self.state is not None:
            out["state"] = normalization.normalize_state(self.state[frames], stats).astype(np.float32)
        if with_frame_ids:
            out["frame_id"] = np.asarray([f"{e}:{s}" for e, s in zip(episode, step)])
        return out

    def _epoch(self, seed: int, epoch: int) -> np.ndarray:
        if self._perm is None or self._perm[:2] != (seed, epoch):
            self._perm = (seed, epoch, np.random.default_rng([int(seed) % 2**63, int(epoch)]).permutation(len(self)))
        return self._perm[2]

    def frames_of_step(self, step: int, global_batch: int, seed: int, process_index: int = 0,
                       process_count: int = 1) -> np.ndarray:
        """Frame indices [global_batch // process_count] of this process's rows of global step `step`:
        positions step * global_batch + row of the concatenated per-epoch permutations."""
        rows = global_batch // process_count
        position = step * global_batch + process_index * rows + np.arange(rows)
        epoch, offset = np.divmod(position, len(self))
        out = np.empty(rows, np.int64)
        for e in np.unique(epoch):
            out[epoch == e] = self._epoch(seed, int(e))[offset[epoch == e]]
        return out

    def batches(self, global_batch: int, seed: int, process_index: int = 0, process_count: int = 1,
                start_step: int = 0):
        """Endless batches of steps start_step, start_step + 1, ...: this process's rows of global batches
        drawn from seeded per-epoch permutations of all frames."""
        if global_batch % process_count:
            raise ValueError(f"global_batch={global_batch} is not divisible by process_count={process_count}")
        step = start_step
        while True:
            yield self.batch(self.frames_of_step(step, global_batch, seed, process_index, process_count))
            step += 1

    def data_state(self, global_batch: int, seed: int) -> dict:
        """JSON identity of the order `batches` draws (cf. order_plan.data_state): it does not depend on the
        process count, since every process takes its rows of one global order."""
        return {"source": "in_memory", "sampler": SAMPLER, "seed": int(seed), "global_batch": int(global_batch),
                "datasets": [{"name": self.name, "weight": 1.0, "fingerprint": self.fingerprint(),
                              "frames": len(self)}]}


# ---------------------------------------------------------------- saving

def _flatten(tree, prefix=""):
    for key, value in tree.items():
        if "/" in str(key) or ":" in str(key):
            raise ValueError(f"episode key {key!r} may not contain '/' or ':'")
        path = f"{prefix}/{key}" if prefix else str(key)
        if isinstance(value, Mapping):
            yield from _flatten(value, path)
        else:
            yield path, value


def save_episodes(path: str, episodes) -> int:
    """Write episodes (nested dicts of arrays/strings/numbers) to one .npz; returns how many. Atomic: a
    study killed mid-write leaves no torn file."""
    from geovla_jax.shared import files

    arrays, count = {}, 0
    for e, episode in enumerate(episodes):
        for key, value in _flatten(episode):
            value = np.asarray(value)
            if value.dtype == object:
                raise ValueError(f"episode {e}: {key} is not a plain array (dtype object)")
            arrays[f"{e}:{key}"] = value
        count += 1
    files.atomic_write(path, lambda tmp: np.savez(tmp, **arrays), suffix=".npz")
    return count


def load_episodes(path: str) -> list[dict]:
    """The episodes of `save_episodes`, in order."""
    episodes: dict[int, dict] = {}
    with np.load(path, allow_pickle=False) as data:
        for name in data.files:
            e, key = name.split(":", 1)
            node = episodes.setdefault(int(e), {})
            *parents, leaf = key.split("/")
            for p in parents:
                node = node.setdefault(p, {})
            value = data[name]
            node[leaf] = str(value) if value.dtype.kind == "U" and value.ndim == 0 else value
    return [episodes[e] for e in sorted(episodes)]
