"""Peak host memory of putting OpenVLA weights onto the train state's FSDP shardings (`weights.sharded`).

  XLA_FLAGS=--xla_force_host_platform_device_count=8 JAX_PLATFORMS=cpu \
      python bench/load_openvla.py --width=1024 --depth=8 --devices=8       # ~1.3 GB bf16 checkpoint

Writes a random checkpoint in OpenVLA's layout (bf16, like openvla-7b) with a Llama of the given width and
depth (vision towers of the paper's sizes unless --small_vision), then loads it into a train state's
shardings on the given devices, sampling the process's resident memory (anonymous pages, i.e. what the
load itself holds, and the total incl. mapped file pages) every 5 ms. On CPU the "devices" are host
memory too, so the placed params themselves are resident at the end: the load's own cost is the peak
above that final level. The whole-tree loader (`openvla.load_vlm`) is measured in the same run for the
ratio.
"""

import argparse
import json
import os
import shutil
import tempfile
import threading
import time

import common


def _rss():
    """(anonymous, total) resident bytes of this process, from /proc/self/status."""
    fields = {}
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(("RssAnon:", "VmRSS:")):
                k, v = line.split(":")
                fields[k] = int(v.split()[0]) * 1024
    return fields.get("RssAnon", 0), fields.get("VmRSS", 0)


class PeakSampler:
    def __init__(self, period_s=0.005):
        self.period_s, self.peak, self._stop = period_s, (0, 0), threading.Event()

    def __enter__(self):
        self.start = _rss()
        self.peak = self.start
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self):
        while not self._stop.is_set():
            anon, total = _rss()
            self.peak = (max(self.peak[0], anon), max(self.peak[1], total))
            time.sleep(self.period_s)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self.end = _rss()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--width", type=int, default=1024)
    ap.add_argument("--depth", type=int, default=8)
    ap.add_argument("--mlp", type=int, default=0, help="0 = 2.6875 x width (Llama-2's 11008/4096)")
    ap.add_argument("--vocab", type=int, default=32064)
    ap.add_argument("--small_vision", action="store_true", help="tiny vision towers (LLM-only measurement)")
    ap.add_argument("--dir", default="", help="where to write the checkpoint (default: a temp dir, removed)")
    args = ap.parse_args()

    import jax
    import ml_dtypes
    import numpy as np
    from safetensors.numpy import save_file

    from geovla_jax.shared import parallel
    from geovla_jax.configs import libero
    from geovla_jax.training.trainer import Trainer
    from geovla_jax.checkpoints import openvla, sharded

    print(common.environment())
    mlp = args.mlp or int(round(args.width * 11008 / 4096 / 64)) * 64
    cfg_json = {
        "arch_specifier": "no-align+fused-gelu-mlp", "image_sizes": [224, 224], "pad_token_id": 32000,
        "use_fused_vision_backbone": True,
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "text_config": {"model_type": "llama", "vocab_size": args.vocab, "hidden_size": args.width,
                        "intermediate_size": mlp, "num_hidden_layers": args.depth, "num_attention_heads": 16,
                        "num_key_value_heads": 16},
    }
    if args.small_vision:
        cfg_json["timm_model_args"] = [dict(patch_size=14, embed_dim=64, depth=2, num_heads=2),
                                       dict(patch_size=14, embed_dim=64, depth=2, num_heads=2)]
    root = args.dir or tempfile.mkdtemp(prefix="openvla_bench_")
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, "config.json"), "w") as f:
        json.dump(cfg_json, f)
    vlm = openvla.read_vlm_config(root)
    plan = openvla.tensor_plan(vlm)
    rng = np.random.default_rng(0)
    t0 = time.time()
    files, part, part_bytes, weight_map = 0, {}, 0, {}
    largest = 0
    for name, slot in plan.items():      # ~2 GB shards, like HF's
        part[name] = rng.standard_normal(slot.shape, np.float32).astype(ml_dtypes.bfloat16)
        part_bytes += part[name].nbytes
        largest = max(largest, part[name].nbytes)
        if part_bytes > 2e9:
            files += 1
            save_file(part, os.path.join(root, f"model-{files:05d}.safetensors"))
            weight_map.update({k: f"model-{files:05d}.safetensors" for k in part})
            part, part_bytes = {}, 0
    if part:
        files += 1
        save_file(part, os.path.join(root, f"model-{files:05d}.safetensors"))
        weight_map.update({k: f"model-{files:05d}.safetensors" for k in part})
    del part
    with open(os.path.join(root, openvla.INDEX_FILE), "w") as f:
        json.dump({"weight_map": weight_map}, f)
    ckpt_bytes = sum(os.path.getsize(os.path.join(root, f)) for f in set(weight_map.values()))
    print(f"checkpoint: {len(plan)} tensors, {ckpt_bytes / 1e9:.2f} GB bf16 in {files} files, largest tensor "
          f"{largest / 1e6:.0f} MB (written in {time.time() - t0:.0f}s)", flush=True)

    config = libero.get_config("paper")
    config.model.vlm = openvla.read_vlm_config(root, base=config.model.vlm)
    config.model.pen.width, config.model.pen.map_size, config.model.pen.grid = 64, 32, 4
    config.model.dit = libero._dit("tiny")
    config.model.vlm.max_text_len = 8
    n = jax.device_count()
    config.train.global_batch = n
    config.train.mesh.data, config.train.mesh.fsdp = 1, n
    trainer = Trainer(config, parallel.make_mesh(config.train.mesh))
    vlm_abstract = trainer.abstract_vlm
    leaves = jax.tree.leaves(vlm_abstract)
    param_bytes = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves)
    biggest = max(int(np.prod(x.shape)) * x.dtype.itemsize for x in leaves)
    print(f"train state VLM params: {param_bytes / 1e9:.2f} GB float32 over {n} devices; largest leaf "
          f"{biggest / 1e6:.0f} MB (one device's slice {biggest / n / 1e6:.0f} MB)", flush=True)

    with PeakSampler() as s:
        t0 = time.time()
        params = sharded.load_sharded(root, config.model.vlm, vlm_abstract,
                                      trainer.state_sharding.params["params"]["vlm"])
        jax.block_until_ready(params)
        dt = time.time() - t0
    gb = lambda x: x / 1e9  # noqa: E731
    print(f"sharded load: {dt:.1f}s; anon RSS start {gb(s.start[0]):.2f} -> peak {gb(s.peak[0]):.2f} -> end "
          f"{gb(s.end[0]):.2f} GB (the load's own transient: {gb(s.peak[0] - s.end[0]):.2f} GB above the placed "
          f"params); total RSS peak {gb(s.peak[1]):.2f} GB", flush=True)
    del params
    with PeakSampler() as w:
        t0 = time.time()
        _, tree = openvla.load_vlm(root, dtype=np.float32, base=config.model.vlm)
        dt = time.time() - t0
    print(f"whole-tree numpy load (load_vlm, float32): {dt:.1f}s; anon RSS peak {gb(w.peak[0] - w.start[0]):.2f} GB "
          f"above its start (the whole VLM on the host, before any device_put)", flush=True)
    del tree
    if not args.dir:
        shutil.rmtree(root)


if __name__ == "__main__":
    main()
