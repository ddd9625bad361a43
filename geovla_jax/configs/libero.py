"""GeoVLA on LIBERO(-like) suites: the paper's configuration and its smaller variants.

Run:
  python train.py --config=configs/libero.py --workdir=/tmp/geovla            # paper (7B, 8 GPUs)
  python train.py --config=configs/libero.py:tiny --workdir=/tmp/geovla_tiny  # 2 CPU cores, seconds
  python train.py --config=configs/libero.py:openvla --workdir=/tmp/ovla \
      --config.model.vlm.checkpoint=/models/openvla-7b --config.data.data_dir=/data/modified_libero_rlds

Variants (the part after ':'): `paper` (default: GeoVLA RLDS layout with depth), `tiny` (toy widths,
same code paths), `small` (random-init small VLM for single-GPU ablations), `openvla` (the 2D
baseline on OpenVLA's published LIBERO RLDS as it is: `*_no_noops`, no depth, axis-angle state; another
suite: --config.data.datasets="(('libero_goal_no_noops',1.0),)"). A mixture names a layout per dataset:
--config.data.datasets="(('libero_spatial',1.0),('libero_spatial_no_noops',1.0,'openvla'))" trains the
depth set with point maps and the RGB-only set in vl_only mode. Every design choice the paper ablates
is a field here; see the one-line comment beside each.
"""

import ml_collections

# OpenVLA's timm ids for the two vision backbones of Prismatic "dinosiglip-224px".
DINOV2_ID = "vit_large_patch14_reg4_dinov2.lvd142m"
SIGLIP_ID = "vit_so400m_patch14_siglip_224"


def _vit(width, depth, heads, mlp, patch, image_size, registers, layerscale, timm_id=""):
    return ml_collections.ConfigDict(dict(
        timm_id=timm_id,           # informational: which timm architecture this mirrors
        width=width, depth=depth, heads=heads, mlp_dim=mlp,
        patch_size=patch, image_size=image_size,
        num_registers=registers,   # DINOv2-reg4 has 4 register tokens; SigLIP none
        layerscale=layerscale,     # DINOv2 uses LayerScale; SigLIP does not
        class_token=registers > 0, # DINOv2 has a CLS token, SigLIP does not
        feature_layer=-2,          # features of the second-to-last block (Prismatic)
        act="gelu",                # MLP activation (OpenVLA's config.json may name gelu_pytorch_tanh)
    ))


def _vlm_paper():
    return ml_collections.ConfigDict(dict(
        checkpoint="",                # path to an HF-format OpenVLA checkpoint dir; "" = random init
        image_size=224,
        dino=_vit(1024, 24, 16, 4096, 14, 224, 4, True, DINOV2_ID),
        siglip=_vit(1152, 27, 16, 4304, 14, 224, 0, False, SIGLIP_ID),
        llm=ml_collections.ConfigDict(dict(
            vocab_size=32064, width=4096, depth=32, heads=32, kv_heads=32, mlp_dim=11008,
            norm_eps=1e-5, rope_theta=10000.0, pad_id=32000,
        )),
        projector_hidden=8704,        # fused GELU MLP 2176 -> 8704 -> 4096 -> 4096
        max_text_len=48,              # prompt tokens after BOS (padded)
        freeze_vision=False,          # paper fine-tunes the whole VLM
        freeze_llm=False,
        remat=True,                   # nn.remat per LLM block
        remat_policy="nothing_saveable",  # what remat keeps for the backward (models/layer_stack.REMAT_POLICIES)
        remat_vision=True,            # remat the ViT blocks too (False: only the LLM's; no effect when vision is frozen)
        scan_layers=True,             # nn.scan over LLM blocks (flat compile time)
    ))


def _vlm_tiny():
    c = _vlm_paper()
    c.checkpoint = "none"
    c.image_size = 32
    c.dino = _vit(32, 3, 2, 64, 8, 32, 4, True, "tiny-dinov2")
    c.siglip = _vit(48, 3, 2, 96, 8, 32, 0, False, "tiny-siglip")
    c.llm = ml_collections.ConfigDict(dict(
        vocab_size=320, width=64, depth=2, heads=4, kv_heads=2, mlp_dim=128,
        norm_eps=1e-5, rope_theta=10000.0, pad_id=259,   # byte tokenizer: pad after 3+255
    ))
    c.projector_hidden = 4 * (c.dino.width + c.siglip.width)   # Prismatic's rule (fused width x 4), as in 7B
    c.max_text_len = 64
    return c


def _vlm_small():
    c = _vlm_paper()
    c.image_size = 64
    c.dino = _vit(192, 4, 3, 768, 8, 64, 4, True, "small-dinov2")
    c.siglip = _vit(192, 4, 3, 768, 8, 64, 0, False, "small-siglip")
    c.llm = ml_collections.ConfigDict(dict(
        vocab_size=320, width=384, depth=4, heads=6, kv_heads=6, mlp_dim=1024,
        norm_eps=1e-5, rope_theta=10000.0, pad_id=259,
    ))
    c.projector_hidden = 768
    return c


def _pen(width, map_size, grid, conv_channels=(64, 128, 128)):
    return ml_collections.ConfigDict(dict(
        encoder="pen",               # ablation: pen | mlp (DP3) | pointnet
        anchor="ee",                 # ablation: ee (token nearest the origin) | max | mean
        pos_encoding="rope3d",       # ablation: rope3d | learned1d
        map_size=map_size,           # point map is map_size x map_size (224 paper)
        conv_channels=conv_channels,
        conv_kernel=7,
        grid=grid,                   # tokens = grid x grid after adaptive max pool (16 paper)
        width=width,                 # token width C (4096 paper)
        heads=8,
        cross_layers=2,              # anchor cross-attends to all tokens
        self_layers=4,               # self-attention over [anchor, tokens]
        mlp_ratio=4,
        rope_base=100.0,             # 3D RoPE wavelength base for coordinates in metres
        rope_scale=100.0,            # coordinates are multiplied by this before rotation (cm)
        baseline_stride=4 if map_size >= 128 else 2,  # mlp/pointnet read every k-th pixel of the map
        dp3_channels=(64, 128, 256),      # encoder mlp (DP3): per-point widths before the max pool
        pointnet_channels=(64, 128, 1024),  # encoder pointnet: per-point widths before the max pool
        pointnet_head=512,                # encoder pointnet: hidden width of its head
    ))


def _dit(size):
    depth, width, heads = {"S": (6, 384, 6), "B": (12, 768, 12), "L": (24, 1024, 16),
                           "tiny": (2, 32, 4)}[size]
    return ml_collections.ConfigDict(dict(
        size=size, depth=depth, width=width, heads=heads, mlp_ratio=4,
        routing="static",            # ablation: static | dynamic | none
        num_experts=2,               # the vl and geo experts
        dynamic_top_k=1,             # top-k for dynamic routing
        load_balance_weight=0.01,    # weight of the load-balancing loss (dynamic routing)
        time_embed_dim=256,          # sinusoid width of t_emb
    ))


# OpenVLA's published LIBERO RLDS sets (openvla/modified_libero_rlds, version 1.0.0): RGB + state, no depth.
OPENVLA_LIBERO = ("libero_spatial_no_noops", "libero_object_no_noops", "libero_goal_no_noops", "libero_10_no_noops")


def _features(openvla: bool = False):
    """Feature map: role -> RLDS feature path ("steps/..." = per step, else per episode; "" = absent).

    The GeoVLA layout (rlds_writer.py, sim/tools/generate.py) is OpenVLA's LIBERO layout plus depth and
    cameras, with Euler state; OpenVLA's own sets have no depth and axis-angle state[3:6].
    """
    return ml_collections.ConfigDict(dict(
        image="steps/observation/image",                # main-camera RGB (OpenVLA: agentview, 256 px JPEG)
        depth="" if openvla else "steps/observation/depth",   # metres along the optical axis
        intrinsics="" if openvla else "steps/observation/camera_intrinsics",   # K [3,3] of the depth image
        extrinsics="" if openvla else "steps/observation/camera_extrinsics",   # camera-to-base [4,4], OpenCV axes
        ee_pos="steps/observation/state[0:3]",          # end-effector position in the base frame
        ee_rot="steps/observation/state[3:6]",          # end-effector orientation (only for point_frame ee_pose)
        ee_rot_format="axis_angle" if openvla else "euler_xyz",   # euler_xyz (R = Rz Ry Rx) | axis_angle
        action="steps/action",                          # [7]: 6 deltas + gripper (last; -1 open, +1 close)
        instruction="steps/language_instruction",       # string, per step or per episode
        model_state=(),                                 # paths concatenated into batch['state'] (ManiSkill2)
    ))


def get_config(arg: str = "paper") -> ml_collections.ConfigDict:
    arg = arg or "paper"
    if arg not in ("paper", "tiny", "small", "openvla"):
        raise ValueError(f"configs/libero.py: unknown variant {arg!r}; use paper, tiny, small or openvla")
    tiny, openvla = arg == "tiny", arg == "openvla"
    c = ml_collections.ConfigDict()
    c.variant = arg
    c.seed = 0

    # ---- model ----
    m = c.model = ml_collections.ConfigDict()
    small = arg == "small"
    m.vlm = _vlm_tiny() if tiny else _vlm_small() if small else _vlm_paper()
    m.pen = (_pen(width=64, map_size=64, grid=4, conv_channels=(16, 32, 32)) if tiny else
             _pen(width=384, map_size=64, grid=8) if small else
             _pen(width=4096, map_size=224, grid=16))
    m.dit = _dit("tiny" if tiny else "S" if small else "B")
    m.action_dim = 7
    m.chunk = 16                      # T: current + 15 future actions
    m.state_dim = 0                   # >0 adds a state condition token c_S (ManiSkill2 setting)
    m.mode_probs = (1 / 3, 1 / 3, 1 / 3)   # per-sample training draw of the modality mode (full, vl_only, geo_only)
    m.use_point_branch = not openvla  # False = the 2D baseline (vl_only throughout, no PEN, no depth read)
    m.cfg_dropout = 0.1               # p of replacing both condition tokens by `uncond` tokens
    m.cfg_scale = 1.5                 # classifier-free guidance scale at inference
    m.compute_dtype = "float32" if tiny else "bfloat16"   # params stay float32
    m.attention = "auto"              # attention kernel: xla | cudnn (fused flash, GPU bf16) | auto (cudnn where it applies)
    m.inference = ml_collections.ConfigDict(dict(   # the policy's form of the model (serving/inference_form.py)
        param_dtype="",               # weight matrices cast once to this ("" = compute_dtype); vectors, ε head, router stay fp32
        scan_layers=False,            # False: VLM layers unrolled (no per-layer weight slicing of a scan)
        fuse_projections=True,        # one matmul for q|k|v, gate|up and the two experts' FFNs
        ddim_loop="unrolled",         # unrolled | fori: DDIM steps as straight-line code or a lax.fori_loop
    ))
    m.point_frame = "ee_translation"  # ee_translation | ee_pose
    m.fused = False                   # set only by serving/inference_form: the policy's fused projections

    # ---- diffusion ----
    d = c.diffusion = ml_collections.ConfigDict()
    d.schedule = "squaredcos_cap_v2"  # squaredcos_cap_v2 | linear
    d.num_train_steps = 100
    d.num_inference_steps = 10        # DDIM steps
    d.repeated_steps = 8              # (t, eps) draws per sample, VLM/PEN run once

    # ---- data ----
    data = c.data = ml_collections.ConfigDict()
    data.source = "synthetic" if tiny else "rlds"   # rlds | synthetic | in_memory (train(data=...))
    data.data_dir = ""                # TFDS data dir holding the datasets
    data.datasets = (((OPENVLA_LIBERO[0], 1.0),) if openvla else (("demo", 1.0),) if tiny else
                     (("libero_spatial", 1.0),))   # (name, weight) or (name, weight, layout in data.layouts)
    data.shuffle_buffer = 10_000      # frames per shuffled block (summed over datasets; ~2 blocks held in memory)
    data.workspace_min = (-1.0, -1.0, -1.0)   # crop of the point map in the EE frame (metres)
    data.workspace_max = (1.0, 1.0, 1.0)
    data.far_clip = 3.0               # depth beyond this is invalid (metres)
    data.features = _features(openvla)   # role -> feature path of datasets without a layout name
    data.layouts = ml_collections.ConfigDict(dict(   # named feature maps; a datasets entry (name, w, layout) picks one
        geovla=_features(), openvla=_features(True)))
    data.split = "train"              # TFDS split to read
    data.depth_scale = 1.0            # stored depth x this = metres (e.g. 0.001 for millimetres)
    data.gripper_close_is_max = True  # raw gripper: larger value = close (LIBERO/generated: +1 close, -1 open)
    data.stats_dir = ""               # statistics/index cache; "" = beside the dataset, else ~/.cache if read-only
    data.allow_order_change = False   # resume even if the checkpoint's data order (datasets, seed, shares) differs
    data.bad_records = "fail"         # a corrupt/truncated/missing record or undecodable frame mid-run: "fail" stops
    #                                   naming shard and record; "skip" masks its rows and counts them (data/bad_records.py)
    data.prompt_template = ("{instruction}" if tiny else   # tiny: 32 byte tokens cannot hold OpenVLA's prompt
                            "In: What action should the robot take to {instruction}?\nOut:")  # OpenVLA prompt
    data.num_parallel_calls = -1      # tf.data map parallelism (-1 = AUTOTUNE)
    data.prefetch = 2                 # batches prefetched by tf.data

    # ---- training ----
    t = c.train = ml_collections.ConfigDict()
    t.global_batch = 16 if tiny else 256
    t.steps = 20 if tiny else 20_000
    t.lr = 1e-3 if tiny else 2e-5
    t.lr_schedule = "constant"        # constant (the paper) | cosine (to lr * final_lr_ratio at train.steps)
    t.warmup_steps = 0                # linear warmup from 0 before the schedule (0 = none)
    t.final_lr_ratio = 0.0            # cosine: the last step's lr as a fraction of lr
    t.weight_decay = 0.0
    t.grad_clip = 1.0
    t.log_every = 5 if tiny else 50
    t.ckpt_every = 10 if tiny else 1000
    t.max_to_keep = 3
    t.keep_period = 0 if tiny else 5000
    t.mesh = ml_collections.ConfigDict(dict(data=1, fsdp=-1))   # -1 = all remaining devices
    t.fsdp_min_bytes = 4 * 2**20      # params >= 4 MiB are sharded along their largest divisible dim
    t.max_nonfinite = 10              # consecutive non-finite steps before training stops
    t.eval_every = 0                  # steps between in-training MJX evaluations (0 = off)
    t.eval_episodes = 2               # initial states per task in each in-training evaluation
    t.peak_tflops = 0.0               # per-device bf16 peak for the logged MFU (989 for H100/H200); 0 = off
    t.compilation_cache = True        # persistent XLA cache: $JAX_COMPILATION_CACHE_DIR, else <workdir>/xla_cache

    # ---- logging (training/metrics.py; metrics.jsonl is always written) ----
    lg = c.log = ml_collections.ConfigDict()
    lg.tensorboard = True             # <workdir>/tensorboard (needs tensorboardX)
    lg.wandb = ""                     # a Weights & Biases project name; "" = off
    lg.wandb_entity = ""              # W&B team or user ("" = your default)
    lg.wandb_mode = ""                # online | offline | disabled; "" = W&B's default (WANDB_MODE)

    # ---- evaluation (eval.py defaults; flags override) ----
    e = c.eval = ml_collections.ConfigDict()
    e.suite = "libero_spatial"        # MJX suite evaluated by default
    e.episodes_per_task = 50          # LIBERO: 50 fixed initial states per task
    e.batch_size = 8 if tiny else 64  # worlds stepped together (split to fit memory)
    e.strategy = "open_loop"          # open_loop | ensemble (CogACT adaptive ensemble)
    e.open_loop_steps = 8             # open loop: actions executed per predicted chunk
    e.ensemble_horizon = 16           # adaptive ensemble: K chunks averaged per step
    e.ensemble_alpha = 0.1            # adaptive ensemble: weights exp(alpha * cosine similarity)
    e.image_size = 0                  # camera resolution; 0 = model.vlm.image_size
    e.max_steps = 0                   # control steps per episode; 0 = the suite's LIBERO limit
    e.num_videos = 2                  # rollouts saved as GIF
    c.lock()  # a misspelt field is an error, not a silently new setting
    return c
