"""OpenVLA weights read straight onto the train state's shardings (FSDP), one device slice at a time.

Why not `openvla.load_vlm` + `jax.device_put`: that materialises the whole VLM on every host (30 GB
of float32 for OpenVLA-7B) before placing it. Here each process reads, for each of its devices, only
the slice of each tensor that device holds under the train state's sharding, converts it to the
param dtype, hands it to the device and lets it go; file pages are dropped from the process after
each tensor (`TensorFile.release`). Peak host memory is about one device's slice of the largest
parameter (a layer-stacked Llama MLP weight: 32 x 4096 x 11008 / fsdp floats), not the model.

Every check happens before any tensor data is read: the checkpoint's tensor list and shapes against
the VLM config (`openvla.check_files`), then the layout each tensor takes against the abstract train state,
naming the tensor, its file and both shapes on a mismatch.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time

import jax
import numpy as np

from geovla_jax.shared.errors import CheckpointError
from geovla_jax.checkpoints import openvla, safetensors_io

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Target:
    """One VLM param leaf and the checkpoint tensors that fill it (one per layer when stacked)."""
    dest: tuple               # path inside the VLM params subtree
    names: tuple              # checkpoint tensor names, in layer order when stacked
    stacked: bool
    perm: tuple | None        # torch -> Flax transpose of each tensor
    shape: tuple              # the leaf's shape in the train state
    dtype: np.dtype


def _node(tree, path):
    for key in path:
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def _flax_shape(slot) -> tuple:
    shape = slot.shape if slot.perm is None else tuple(slot.shape[i] for i in slot.perm)
    return shape if slot.n is None else (slot.n,) + shape


def placement_plan(vlm_config, abstract_vlm: dict, found: dict, where: str = "params/vlm") -> list[Target]:
    """Targets for every leaf of `abstract_vlm` (ShapeDtypeStructs), checked against the checkpoint."""
    groups: dict = {}
    for name, slot in openvla.tensor_plan(vlm_config).items():
        dest, stacked = slot.dest, slot.n is not None
        if stacked and _node(abstract_vlm, dest) is None:       # unscanned layers: layers_<i>/...
            dest = tuple(f"layers_{slot.index}" if k == "layers" and i == len(dest) - 3 else k
                         for i, k in enumerate(dest))
            stacked = False
        groups.setdefault((dest, stacked), []).append((slot.index if stacked else 0, name, slot))
    targets, covered = [], set()
    for (dest, stacked), entries in sorted(groups.items()):
        entries.sort()
        leaf = _node(abstract_vlm, dest)
        name, slot = entries[0][1], entries[0][2]
        fname = os.path.basename(found[name][0])
        want = _flax_shape(slot) if stacked else _flax_shape(slot._replace(n=None))
        if leaf is None or not hasattr(leaf, "shape"):
            raise CheckpointError(f"{fname}: tensor {name} has no place in the train state ({where}/"
                                  f"{'/'.join(dest)} does not exist): the model config and the checkpoint disagree")
        if tuple(leaf.shape) != want:
            raise CheckpointError(f"{fname}: tensor {name} {tuple(found[name][1].shape)} becomes {want} in the "
                                  f"model's layout, but the train state's {where}/{'/'.join(dest)} has shape "
                                  f"{tuple(leaf.shape)}")
        covered.add(dest)
        targets.append(Target(dest, tuple(e[1] for e in entries), stacked, slot.perm, want, np.dtype(leaf.dtype)))
    leaves = jax.tree_util.tree_flatten_with_path(abstract_vlm)[0]
    uncovered = ["/".join(str(k.key) for k in p) for p, _ in leaves
                 if tuple(str(k.key) for k in p) not in covered]
    if uncovered:
        raise CheckpointError(f"the checkpoint has no tensor for {len(uncovered)} train-state params "
                              f"({where}/{uncovered[0]}, ...)")
    return targets


def _device_slice(target: Target, index: tuple, files: dict, found: dict) -> np.ndarray:
    """The part `index` of one target leaf, read from the mapped files, in the leaf's dtype."""
    def view(name):
        v = files[found[name][0]](name)
        return v if target.perm is None else v.transpose(target.perm)

    if not target.stacked:
        out = np.array(view(target.names[0])[index], dtype=target.dtype)
        files[found[target.names[0]][0]].release(target.names[0])
        return out
    layers = range(len(target.names))[index[0]]
    first = view(target.names[layers[0]])[index[1:]]
    out = np.empty((len(layers),) + first.shape, target.dtype)
    for j, layer in enumerate(layers):
        name = target.names[layer]
        out[j] = view(name)[index[1:]]
        files[found[name][0]].release(name)
    return out


def load_sharded(path: str, vlm_config, abstract_vlm: dict, shardings: dict, where: str = "params/vlm") -> dict:
    """OpenVLA checkpoint dir -> the VLM params subtree as global jax.Arrays on `shardings`.

    abstract_vlm: ShapeDtypeStructs of the VLM subtree of the train state (its dtypes are the param
    dtypes the tensors are converted to); shardings: the same tree of jax.sharding.Sharding.
    """
    found = openvla.check_files(path, vlm_config)
    targets = placement_plan(vlm_config, abstract_vlm, found, where)
    t0, nbytes, out = time.time(), 0, {}
    with contextlib.ExitStack() as stack:
        files = {f: stack.enter_context(safetensors_io.open_tensors(f)) for f in sorted({v[0] for v in found.values()})}
        for target in targets:
            sharding = _node(shardings, target.dest)
            pieces = []
            for device, index in sharding.addressable_devices_indices_map(target.shape).items():
                piece = jax.device_put(_device_slice(target, index, files, found), device)
                piece.block_until_ready()   # the host copy may go before the next slice is read
                pieces.append(piece)
                nbytes += piece.nbytes
            array = jax.make_array_from_single_device_arrays(target.shape, sharding, pieces)
            node = out
            for key in target.dest[:-1]:
                node = node.setdefault(key, {})
            node[target.dest[-1]] = array
    log.warning("loaded %d VLM params (%.2f GB on this process's devices) from %s in %.1f s",
                len(targets), nbytes / 1e9, path, time.time() - t0)
    return out
