"""GeoVLA = VLM (F_VL) + point encoder (F_P) + 3D-enhanced action expert, with its loss and sampler.

The VLM and point encoder run once per sample; the action expert runs once per diffusion draw
(`repeated_steps`) and once per DDIM step, so `encode` and `denoise` are separate methods and the
training loss / sampler call them through `model.apply(..., method=...)`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import flax.linen as nn

from geovla_jax.models import diffusion
from geovla_jax.models.dit import ActionExpert, MODE_FULL, MODE_GEO_ONLY, MODE_NAMES, MODE_VL_ONLY
from geovla_jax.models.pen import make_point_encoder
from geovla_jax.models.prismatic import PrismaticVLM, image_to_pixel_values

class GeoVLA(nn.Module):
    """config: config.model. Its `attention` field picks the attention kernel of every block; `fused`
    (set only by serving/inference_form.inference_config) selects the inference form's fused params."""
    config: object

    def setup(self):
        c = self.config
        dtype = jnp.dtype(c.compute_dtype)
        attention, fused = c.attention, c.fused
        self.vlm = PrismaticVLM(c.vlm, dtype, attention, fused, name="vlm")
        self.point_encoder = (make_point_encoder(c.pen, dtype, "pen", attention, fused)
                              if c.use_point_branch else None)
        self.action_expert = ActionExpert(c.dit, c.action_dim, c.chunk, c.state_dim, dtype, attention, fused,
                                          name="action_expert")

    def encode(self, batch, modes):
        """(F_VL [B, D_llm], F_P [B, C]) with the dropped modality's input masked per `modes` [B].

        modes=None: nothing is dropped (inference), and the prompt mask is the tokenizer's right padding,
        which lets the LLM mask keys by length (a cuDNN-native mask) instead of by a [B, S, S] bias.
        """
        pixel_values = image_to_pixel_values(batch["image"])
        vision_mask = None if modes is None else modes != MODE_GEO_ONLY
        out = self.vlm(pixel_values, batch["input_ids"], batch["attention_mask"], vision_mask,
                       right_padded=modes is None)
        f_vl = out["cognition"]
        b = batch["image"].shape[0]
        if self.point_encoder is None:
            return f_vl, jnp.zeros((b, self.config.pen.width), f_vl.dtype)
        valid = batch["point_valid"]
        if modes is not None:
            valid = valid & (modes != MODE_VL_ONLY)[:, None, None]
        return f_vl, self.point_encoder(batch["points"], valid)

    def denoise(self, x_t, t, f_vl, f_geo, modes, uncond, state=None):
        return self.action_expert(x_t, t, f_vl, f_geo, modes, uncond, state)

    def __call__(self, batch, x_t, t, modes, uncond):
        f_vl, f_geo = self.encode(batch, modes)
        return self.denoise(x_t, t, f_vl, f_geo, modes, uncond, batch.get("state"))


def sample_modes(rng, config, batch_size: int):
    """Per-sample modality mode [B] drawn with config.model.mode_probs (vl_only for the 2D baseline)."""
    m = config.model
    if not m.use_point_branch:
        return jnp.full((batch_size,), MODE_VL_ONLY, jnp.int32)
    probs = jnp.asarray(m.mode_probs, jnp.float32)
    return jax.random.choice(rng, 3, (batch_size,), p=probs / probs.sum()).astype(jnp.int32)


def inference_modes(config, batch_size: int):
    mode = MODE_FULL if config.model.use_point_branch else MODE_VL_ONLY
    return jnp.full((batch_size,), mode, jnp.int32)


def compute_loss(model: GeoVLA, params, batch, rng, config, modes=None):
    """ε-prediction loss with `repeated_steps` (t, ε) draws per sample; returns (loss, metrics).

    `modes` [B] overrides the random modality draw (tests use it to isolate experts). Rows whose
    `has_points` [B] is False (no point map: an RGB-only dataset) train in vl_only mode whatever the draw.
    """
    m, d = config.model, config.diffusion
    b = batch["actions"].shape[0]
    r = d.repeated_steps
    rng_mode, rng_cfg, rng_t, rng_eps = jax.random.split(rng, 4)
    if modes is None:
        modes = sample_modes(rng_mode, config, b)
    if "has_points" in batch:
        modes = jnp.where(batch["has_points"], modes, MODE_VL_ONLY).astype(jnp.int32)
    uncond = jax.random.bernoulli(rng_cfg, m.cfg_dropout, (b,))
    f_vl, f_geo = model.apply(params, batch, modes, method=GeoVLA.encode)

    sched = diffusion.make_schedule(d.num_train_steps, d.schedule)
    rep = lambda x: None if x is None else jnp.repeat(x, r, axis=0)
    actions, mask = rep(batch["actions"]), rep(batch["action_mask"])
    t = diffusion.sample_timesteps(rng_t, sched, (b * r,))
    eps = jax.random.normal(rng_eps, actions.shape, jnp.float32)
    x_t = diffusion.add_noise(sched, actions, eps, t)
    eps_pred, aux = model.apply(params, x_t, t, rep(f_vl), rep(f_geo), rep(modes), rep(uncond),
                                rep(batch.get("state")), method=GeoVLA.denoise)
    diff_loss = diffusion.epsilon_loss(eps_pred, eps, mask)
    loss = diff_loss + (m.dit.load_balance_weight * aux if m.dit.routing == "dynamic" else 0.0)

    per_sample = (jnp.square(eps_pred - eps) * mask[..., None]).sum((1, 2)) / jnp.maximum(
        mask.sum(1) * eps.shape[-1], 1)
    metrics = {"loss": loss, "diffusion_loss": diff_loss, "router_aux": aux}
    rmodes = rep(modes)
    for i, name in enumerate(MODE_NAMES):
        sel = (rmodes == i).astype(jnp.float32)
        metrics[f"loss_{name}"] = (per_sample * sel).sum() / jnp.maximum(sel.sum(), 1.0)
        metrics[f"frac_{name}"] = sel.mean()
    return loss, metrics


def sample_actions(model: GeoVLA, params, batch, rng, config, num_steps=None, cfg_scale=None, modes=None):
    """DDIM (η = 0) with classifier-free guidance -> normalised actions [B, T, A] in [-1, 1].

    modes=None: the inference modes (nothing dropped, see GeoVLA.encode).
    """
    f_vl, f_geo = model.apply(params, batch, modes, method=GeoVLA.encode)
    modes = inference_modes(config, batch["image"].shape[0]) if modes is None else modes
    return actions_from_features(model, params, f_vl, f_geo, modes, rng, config, num_steps, cfg_scale,
                                 batch.get("state"))


def actions_from_features(model: GeoVLA, params, f_vl, f_geo, modes, rng, config, num_steps=None, cfg_scale=None,
                          state=None):
    """The sampler after `encode`: DDIM over the action expert from F_VL [B, D], F_P [B, C] -> [B, T, A].

    The loop is unrolled or a fori_loop per config.model.inference.ddim_loop (the same numbers).
    """
    m, d = config.model, config.diffusion
    num_steps = d.num_inference_steps if num_steps is None else num_steps
    cfg_scale = m.cfg_scale if cfg_scale is None else cfg_scale
    b = f_vl.shape[0]
    sched = diffusion.make_schedule(d.num_train_steps, d.schedule)
    guided = cfg_scale != 1.0
    cat = lambda x: None if x is None else jnp.concatenate([x, x], axis=0)
    if guided:  # conditional and unconditional halves in one call
        f_vl2, f_geo2, modes2, state2 = cat(f_vl), cat(f_geo), cat(modes), cat(state)
        uncond2 = jnp.concatenate([jnp.zeros((b,), bool), jnp.ones((b,), bool)])

    def eps_fn(x, t):
        if not guided:
            eps, _ = model.apply(params, x, t, f_vl, f_geo, modes, jnp.zeros((b,), bool), state,
                                 method=GeoVLA.denoise)
            return eps
        eps, _ = model.apply(params, cat(x), cat(t), f_vl2, f_geo2, modes2, uncond2, state2,
                             method=GeoVLA.denoise)
        cond, unc = eps[:b], eps[b:]
        return unc + cfg_scale * (cond - unc)

    x_T = jax.random.normal(rng, (b, m.chunk, m.action_dim), jnp.float32)
    return jnp.clip(diffusion.ddim_sample(eps_fn, x_T, sched, num_steps, loop=m.inference.ddim_loop), -1.0, 1.0)


def init_params(model: GeoVLA, config, rng, batch):
    """Initialise from a batch (only its shapes matter); jit- and eval_shape-friendly."""
    b = batch["image"].shape[0]
    m = config.model
    x = jnp.zeros((b, m.chunk, m.action_dim), jnp.float32)
    t = jnp.zeros((b,), jnp.int32)
    modes = jnp.zeros((b,), jnp.int32)
    return model.init(rng, batch, x, t, modes, jnp.zeros((b,), bool))


def abstract_params(config):
    """Shapes/dtypes of the params pytree ({'params': ...}) of `config`, without allocating or compiling."""
    from geovla_jax.shared.batch import model_input_shapes

    model = GeoVLA(config.model)
    batch = {k: jax.ShapeDtypeStruct(s, d) for k, (s, d) in model_input_shapes(config, 1).items()}
    return jax.eval_shape(lambda r, b: init_params(model, config, r, b), jax.random.PRNGKey(0), batch)
