"""The ray-cast RGB-D camera: analytic depth of a plane and a box, the data pipeline's conventions, and
parity of the tiled caster with `mjx.ray` (same geom at every pixel, same distance, same colour)."""

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from geovla_jax.shared import geometry
from geovla_jax.sim import camera, objects
from geovla_jax.sim import env as sim_env

SIZE = 32
BOX_POS, BOX_HALF = np.array([0.02, -0.03, 0.05]), np.array([0.05, 0.04, 0.05])
BOX_RGBA = (0.2, 0.6, 0.9, 1.0)
EYE, TARGET = (0.35, 0.12, 0.45), (0.0, 0.0, 0.02)

PLANE_AND_BOX = f"""
<mujoco><asset><material name="m"/></asset><worldbody>
  <geom name="floor" type="plane" size="0 0 1" rgba="0.5 0.5 0.5 1"/>
  <geom name="box" type="box" pos="{' '.join(map(str, BOX_POS))}" size="{' '.join(map(str, BOX_HALF))}"
        rgba="{' '.join(map(str, BOX_RGBA))}"/>
  <body pos="5 5 -5"><joint type="slide"/><geom type="sphere" size="0.01" rgba="0 0 0 0"/></body>
</worldbody></mujoco>"""   # the invisible body gives MJX's kinematics a degree of freedom


@pytest.fixture(scope="module")
def rendered():
    m = mujoco.MjModel.from_xml_string(PLANE_AND_BOX)
    mx = mjx.put_model(m)
    d = mjx.kinematics(mx, mjx.make_data(mx))
    K = geometry.intrinsics_from_fov(SIZE, SIZE, 55.0)
    cam = geometry.look_at(EYE, TARGET)
    image, depth = jax.jit(camera.render, static_argnums=(4, 5))(mx, d, K, cam, SIZE, SIZE)
    return np.asarray(image), np.asarray(depth), np.asarray(K), np.asarray(cam)


def _analytic_depth(K, cam):
    """Numpy ray casting of the same scene: plane z = 0 and the axis-aligned box (slab method)."""
    v, u = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ cam[:3, :3].T
    eye = cam[:3, 3]
    t_plane = np.where(dirs[..., 2] < 0, -eye[2] / np.where(dirs[..., 2] < 0, dirs[..., 2], -1), np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (BOX_POS - BOX_HALF - eye) / dirs
        t2 = (BOX_POS + BOX_HALF - eye) / dirs
    t_near = np.minimum(t1, t2).max(-1)
    t_far = np.maximum(t1, t2).min(-1)
    t_box = np.where((t_near <= t_far) & (t_near > 0), t_near, np.inf)
    return np.minimum(t_plane, t_box), t_box < t_plane


def test_depth_of_plane_and_box_matches_analytic_ray_casting(rendered):
    image, depth, K, cam = rendered
    expected, on_box = _analytic_depth(K, cam)
    assert on_box.sum() > 20 and (~on_box).sum() > 20      # both surfaces are in view
    np.testing.assert_allclose(depth, expected, atol=1e-4)


def test_box_top_face_back_projects_to_its_height(rendered):
    image, depth, K, cam = rendered
    points, valid = geometry.depth_to_points(depth, K, cam, np.zeros(3))
    points = np.asarray(points)
    inside_top = (np.all(np.abs(points[..., :2] - BOX_POS[:2]) < BOX_HALF[:2] - 0.003, -1)
                  & (points[..., 2] > 0.01))
    assert inside_top.sum() > 10
    np.testing.assert_allclose(points[inside_top][:, 2], BOX_POS[2] + BOX_HALF[2], atol=1e-4)
    _, on_box = _analytic_depth(K, cam)
    floor = np.asarray(valid) & ~on_box
    np.testing.assert_allclose(points[floor][:, 2], 0.0, atol=1e-4)


def test_lit_top_face_colour_is_albedo_times_lambert_shading(rendered):
    image, depth, K, cam = rendered
    _, on_box = _analytic_depth(K, cam)
    points, _ = geometry.depth_to_points(depth, K, cam, np.zeros(3))
    top = on_box & (np.abs(np.asarray(points)[..., 2] - 0.1) < 1e-3)
    shade = camera.AMBIENT + (1 - camera.AMBIENT) * camera.LIGHT_DIR[2]
    expected = np.round(np.array(BOX_RGBA[:3]) * shade * 255)
    np.testing.assert_allclose(image[top].astype(float), np.broadcast_to(expected, image[top].shape), atol=1)


def test_rays_that_miss_everything_have_zero_depth_and_black_colour():
    m = mujoco.MjModel.from_xml_string(PLANE_AND_BOX)
    mx = mjx.put_model(m)
    d = mjx.kinematics(mx, mjx.make_data(mx))
    K = geometry.intrinsics_from_fov(8, 8, 40.0)
    up = geometry.look_at((0.0, 0.0, 0.5), (1.0, 0.0, 1.5))      # looking at the sky
    image, depth = jax.jit(camera.render, static_argnums=(4, 5))(mx, d, K, up, 8, 8)
    assert np.all(np.asarray(depth) == 0) and np.all(np.asarray(image) == 0)


@pytest.fixture(scope="module")
def goal_env():
    return sim_env.make_env("libero_goal", image_size=SIZE)


CREAM_CHEESE = 6          # libero_goal "put the cream cheese in the bowl": the cream cheese rides in slot 0


def test_env_observation_matches_the_batch_contract_and_projection(goal_env):
    n = 8
    state = goal_env.reset(jax.random.PRNGKey(0), np.full(n, CREAM_CHEESE), np.arange(n))
    obs = jax.device_get(goal_env.observe(state))
    assert obs["image"].dtype == np.uint8 and obs["image"].shape == (n, SIZE, SIZE, 3)
    assert obs["depth"].dtype == np.float32 and obs["depth"].shape == (n, SIZE, SIZE)
    assert obs["camera_intrinsics"].shape == (n, 3, 3) and obs["camera_extrinsics"].shape == (n, 4, 4)
    assert obs["state"].shape == (n, 8)
    np.testing.assert_allclose(obs["camera_intrinsics"][0],
                               geometry.intrinsics_from_fov(SIZE, SIZE, sim_env.AGENTVIEW["fovy_deg"]))
    # The top face of the cream cheese projects (u = column, v = row) onto a pixel of its colour (albedo
    # times one shading factor for all three channels) at the depth of that face.
    cheese = objects.CATEGORIES["cream_cheese"]
    slot = goal_env.core.index.slot_qpos[0]
    top = np.asarray(state.data.qpos)[:, slot:slot + 3] + np.array([0, 0, cheese.parts[0].size[2] * 2])
    uvz = np.asarray(geometry.project_points(jnp.asarray(top)[:, None], obs["camera_intrinsics"],
                                             obs["camera_extrinsics"]))[:, 0]
    albedo = np.array(cheese.parts[0].rgba[:3])
    points, _ = geometry.depth_to_points(obs["depth"], obs["camera_intrinsics"], obs["camera_extrinsics"],
                                         np.zeros((n, 3)))
    for w in range(n):
        col, row = int(round(uvz[w, 0])), int(round(uvz[w, 1]))
        shade = obs["image"][w, row, col] / 255.0 / albedo
        assert camera.AMBIENT - 0.02 < shade.min() and shade.max() < 1.02 and np.ptp(shade) < 0.03, (w, shade)
        np.testing.assert_allclose(np.asarray(points)[w, row, col, 2], top[w, 2], atol=2e-3)   # on that face
        assert np.linalg.norm(np.asarray(points)[w, row, col, :2] - top[w, :2]) < 0.03
    # state = (x, y, z, roll, pitch, yaw, fingers) from the joint chain.
    np.testing.assert_allclose(obs["state"][:, :3], np.asarray(state.data.qpos)[:, :3], atol=1e-6)


def test_camera_viewpoint_variation_keeps_back_projected_scene_in_the_base_frame(goal_env):
    n = 8
    base = goal_env.reset(jax.random.PRNGKey(0), np.arange(n) % 10, np.arange(n))
    turned = goal_env.reset(jax.random.PRNGKey(0), np.arange(n) % 10, np.arange(n),
                            variation={"kind": "camera", "level": 30})
    e0, e1 = np.asarray(base.cam_to_base[0]), np.asarray(turned.cam_to_base[0])
    target = np.array(sim_env.AGENTVIEW["target"])
    rel0, rel1 = e0[:3, 3] - target, e1[:3, 3] - target
    np.testing.assert_allclose(np.degrees(np.arctan2(rel1[1], rel1[0]) - np.arctan2(rel0[1], rel0[0])), 30, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(rel1), np.linalg.norm(rel0), atol=1e-6)
    obs = jax.device_get(goal_env.observe(turned))
    points, valid = geometry.depth_to_points(obs["depth"], obs["camera_intrinsics"], obs["camera_extrinsics"],
                                             np.zeros((n, 3)))
    z = np.asarray(points)[np.asarray(valid)][:, 2]
    assert z.min() > -1e-3                            # nothing below the table top
    assert np.mean(np.abs(z) < 1e-3) > 0.3            # much of the view is the table plane at z = 0


# ---------------------------------------------------------------- parity with mjx.ray

ZOO = """
<mujoco><asset><material name="clear" rgba="1 1 1 0"/><material name="solid" rgba="1 1 1 1"/></asset><worldbody>
  <geom name="floor" type="plane" size="0 0 1" rgba="0.5 0.5 0.5 1"/>
  <geom name="sign" type="plane" size="0.12 0.08 1" pos="-0.25 0.1 0.12" euler="0 1.1 0.3" rgba="0.9 0.9 0.2 1"/>
  <geom name="crate" type="box" size="0.06 0.05 0.04" pos="0.02 -0.03 0.04" euler="0 0 0.4" rgba="0.2 0.6 0.9 1"/>
  <geom name="lid" type="box" size="0.03 0.03 0.01" pos="0.02 -0.03 0.09" euler="0 0 0.4" rgba="0.9 0.3 0.2 1"/>
  <geom name="tile_a" type="box" size="0.05 0.04 0.005" pos="-0.1 -0.15 0.005" rgba="0.3 0.8 0.3 1"/>
  <geom name="tile_b" type="box" size="0.04 0.05 0.005" pos="-0.08 -0.13 0.005" rgba="0.8 0.3 0.8 1"/>
  <geom name="tilted" type="box" size="0.03 0.02 0.05" pos="-0.12 0.12 0.06" euler="0.5 0.3 0.2" rgba="0.6 0.4 0.2 1"/>
  <geom name="ball" type="sphere" size="0.035" pos="0.1 0.1 0.035" rgba="0.1 0.7 0.2 1"/>
  <geom name="dent" type="sphere" size="0.03" pos="0.07 0.0 0.05" rgba="0.7 0.7 0.1 1"/>
  <geom name="log" type="capsule" fromto="-0.15 -0.02 0.03 0.0 0.2 0.03" size="0.025" rgba="0.5 0.3 0.1 1"/>
  <geom name="pole" type="capsule" fromto="0.12 -0.12 0.0 0.05 -0.18 0.2" size="0.015" rgba="0.8 0.8 0.8 1"/>
  <geom name="ghost" type="box" size="0.08 0.08 0.08" pos="0.15 0.0 0.1" rgba="1 0 0 0"/>
  <geom name="glass" type="sphere" size="0.05" pos="0.0 0.15 0.08" material="clear"/>
  <geom name="painted" type="box" size="0.02 0.02 0.02" pos="0.12 -0.02 0.02" material="solid" rgba="0.4 0.4 0.9 0"/>
  <geom name="dome" type="sphere" size="0.2" pos="2 2 0.5" rgba="0.6 0.2 0.6 1"/>
  <geom name="behind" type="box" size="0.05 0.05 0.05" pos="0.8 0.3 0.6" rgba="0.1 0.1 0.1 1"/>
  <body pos="5 5 -5"><joint type="slide"/><geom type="sphere" size="0.01" rgba="0 0 0 0"/></body>
</worldbody></mujoco>"""
# Ties: tile_a / tile_b share their top face (mjx.ray keeps the lower id); lid sits flush on crate; dent cuts
# into crate. Hidden: ghost (alpha 0, no material), glass (material alpha 0); painted shows (material alpha 1).
ZOO_H, ZOO_W = 40, 56          # not whole 16-px tiles: the padded border must not change anything
ZOO_EYES = (((0.3, 0.12, 0.28), (0.0, 0.0, 0.03)),       # overview
            ((-0.3, -0.4, 0.3), (0.0, 0.0, 0.05)),       # far side
            ((0.05, 0.02, -0.25), (0.0, 0.0, 0.05)),     # under the floor: planes are one-sided, objects show
            ((0.12, -0.1, 0.1), (0.09, -0.15, 0.1)),     # against the pole: its bound crosses the image plane
            ((2.0, 2.0, 0.5), (2.5, 2.0, 0.6)),          # inside the dome: every ray hits it from within
            ((0.3, -0.35, 0.25), (-0.05, 0.0, 0.02)))    # per-world sizes/colours: crate hidden, ball grown
TIE_REL, GRAZE_PX, MAX_AMBIGUOUS = 1e-5, 1e-3, 1e-3


@pytest.fixture(scope="module")
def zoo():
    m = mujoco.MjModel.from_xml_string(ZOO)
    mx = mjx.put_model(m)
    n = len(ZOO_EYES)
    d = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), mjx.kinematics(mx, mjx.make_data(mx)))
    size = np.repeat(np.asarray(m.geom_size)[None], n, 0).astype(np.float32)
    rgba = np.repeat(np.asarray(m.geom_rgba)[None], n, 0).astype(np.float32)
    ids = {name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name) for name in ("crate", "ball")}
    rgba[-1, ids["crate"], 3] = 0.0
    size[-1, ids["ball"], 0] *= 1.5
    K = np.asarray(geometry.intrinsics_from_fov(ZOO_W, ZOO_H, 60.0))
    cams = jnp.stack([geometry.look_at(eye, target) for eye, target in ZOO_EYES])

    def reference(d, size, rgba, cam):
        mw = mx.replace(geom_size=size, geom_rgba=rgba)
        origin, dirs = camera.pixel_rays(K, cam, ZOO_H, ZOO_W)
        dist, gid = jax.vmap(lambda vec: mjx.ray(mw, d, origin, vec))(dirs)
        image, depth = camera.render_mjx_ray(mw, d, K, cam, ZOO_H, ZOO_W)
        return dist, gid, image, depth

    ref = jax.device_get(jax.jit(jax.vmap(reference))(d, size, rgba, cams))
    return dict(m=m, mx=mx, d=d, size=size, rgba=rgba, K=K, cams=cams, ref=ref)


def _nearest64(m, pos, mat, size, vis, eye, vec):
    """Float64 nearest visible geom on one ray (MuJoCo's C `mju_rayGeom`): (distance, id), (inf, -1) if none."""
    best = (np.inf, -1)
    for g in np.nonzero(vis)[0]:
        dist = mujoco.mju_rayGeom(pos[g], mat[g].reshape(9), size[g], eye, vec, int(m.geom_type[g]))
        if 0 <= dist < best[0]:
            best = (dist, g)
    return best


def _float64_probe(m, scene, w, p, width, only=None):
    """Float64 (winner id, distance of each geom in `only`) on the ray of pixel p and on the rays GRAZE_PX
    pixels left, right, above and below it: a list of five (winner, {geom: distance}) pairs."""
    pos, mat, size, vis, K, cam = (np.asarray(a[w], np.float64) for a in scene)
    row, col = divmod(int(p), width)
    out = []
    for du, dv in ((0, 0), (GRAZE_PX, 0), (-GRAZE_PX, 0), (0, GRAZE_PX), (0, -GRAZE_PX)):
        vec = cam[:3, :3] @ np.array([(col + du - K[0, 2]) / K[0, 0], (row + dv - K[1, 2]) / K[1, 1], 1.0])
        out.append((_nearest64(m, pos, mat, size, vis, cam[:3, 3], vec)[1],
                    {g: _nearest64(m, pos, mat, size, np.arange(len(vis)) == g, cam[:3, 3], vec)[0]
                     for g in only or ()}))
    return out


def _assert_same_hits(m, scene, dist, gid, ref_dist, ref_gid, width):
    """Same geom at every pixel but ties and grazing edges; there, the same distance (float32 rounding).

    In float64: a pixel may hit another geom only if its two geoms tie (distances within TIE_REL) or
    both win within GRAZE_PX pixels of its centre (an edge through the pixel), and at most a
    MAX_AMBIGUOUS fraction of pixels may. On the same geom, a distance that differs from mjx.ray's by more
    than 2e-6 relative must lie within 1e-5 relative of the float64 one plus how much that changes within
    GRAZE_PX pixels (sphere and capsule roots lose digits near silhouettes, alike in both casters).
    """
    differ = np.argwhere(gid != ref_gid)
    assert len(differ) <= MAX_AMBIGUOUS * gid.size, f"{len(differ)} of {gid.size} pixels hit another geom"
    for w, p in differ:
        pair = {int(gid[w, p]), int(ref_gid[w, p])}
        probe = _float64_probe(m, scene, w, p, width, pair - {-1})
        dists = list(probe[0][1].values())
        tie = len(dists) == 2 and abs(dists[0] - dists[1]) <= TIE_REL * min(dists)
        assert tie or pair <= {winner for winner, _ in probe}, (
            f"world {w} pixel {divmod(int(p), width)}: caster hit {gid[w, p]}, mjx.ray {ref_gid[w, p]}, "
            f"float64 winners near the pixel {[winner for winner, _ in probe]}")
    same = (gid == ref_gid) & (ref_gid >= 0)
    np.testing.assert_array_equal(dist[gid < 0], -1.0)
    close = np.abs(dist - ref_dist) <= 2e-6 * ref_dist
    for w, p in np.argwhere(same & ~close):
        probe = [d[int(gid[w, p])] for _, d in _float64_probe(m, scene, w, p, width, [int(gid[w, p])])]
        spread = max(abs(d - probe[0]) for d in probe)
        assert abs(dist[w, p] - probe[0]) <= 1e-5 * probe[0] + spread, (w, p, dist[w, p], ref_dist[w, p], probe)
    return same


def _lambert64(m, pos, mat, size, rgba, K, cam, dist, gid, width):
    """Float64 colours [P,3] of hits by the documented shading (albedo x (ambient + diffuse) with the outward
    normal turned to the camera: plane +z, sphere radial, capsule off its axis segment, box the face of
    the largest |local| / size), and which box hits lie within 1e-3 of an edge (face ambiguous)."""
    rows, cols = np.divmod(np.arange(len(gid)), width)
    rays = np.stack([(cols - K[0, 2]) / K[0, 0], (rows - K[1, 2]) / K[1, 1], np.ones(len(gid))], -1) @ cam[:3, :3].T
    g = np.maximum(gid, 0)
    t, s = np.asarray(m.geom_type)[g][:, None], size[g]
    local = np.einsum("pji,pj->pi", mat[g], cam[:3, 3] + dist[:, None] * rays - pos[g])
    ratio = np.abs(local) / np.maximum(s, 1e-6)
    axial = np.zeros_like(local)
    axial[:, 2] = np.clip(local[:, 2], -s[:, 1], s[:, 1])
    normal = np.select([t == mujoco.mjtGeom.mjGEOM_PLANE, t == mujoco.mjtGeom.mjGEOM_SPHERE,
                        t == mujoco.mjtGeom.mjGEOM_CAPSULE],
                       [np.array([0.0, 0.0, 1.0]), local, local - axial], np.eye(3)[ratio.argmax(1)] * np.sign(local))
    top2 = np.sort(ratio, 1)[:, -2:]
    edge = (t[:, 0] == mujoco.mjtGeom.mjGEOM_BOX) & (top2[:, 1] - top2[:, 0] < 1e-3)
    normal = np.einsum("pij,pj->pi", mat[g], normal / np.linalg.norm(normal, axis=1, keepdims=True))
    normal *= np.where(np.sum(normal * rays, 1) > 0, -1.0, 1.0)[:, None]
    light = camera.AMBIENT + (1 - camera.AMBIENT) * np.clip(normal @ camera.LIGHT_DIR, 0.0, 1.0)
    return np.round(rgba[g, :3] * light[:, None] * 255), edge


@pytest.mark.parametrize("options", [{}, dict(tile=8, k_slots=2, chunk=2, batch_tiles=3)],
                         ids=["defaults", "small_tiles_slots_chunks_batches"])
def test_caster_hits_what_mjx_ray_hits_at_the_same_distance_and_colour(zoo, options):
    mx, d, size, rgba, K, cams = (zoo[k] for k in ("mx", "d", "size", "rgba", "K", "cams"))
    ref_dist, ref_gid, ref_image, ref_depth = zoo["ref"]

    caster = jax.jit(lambda d, size, rgba, cams: camera.render_batch(
        mx, d, K, cams, ZOO_H, ZOO_W, geom_size=size, geom_rgba=rgba, with_hits=True, **options))
    image, depth, hits = jax.device_get(caster(d, size, rgba, cams))
    dist, gid = hits["dist"], hits["gid"]
    seen = [{mujoco.mj_id2name(zoo["m"], mujoco.mjtObj.mjOBJ_GEOM, g) for g in np.unique(w) if g >= 0}
            for w in ref_gid]                  # every situation the worlds are meant to show is in view
    assert {"sign", "crate", "lid", "tile_a", "tilted", "ball", "dent", "log", "pole", "painted"} <= seen[0]
    assert {"tile_a", "tile_b"} <= seen[1] and "floor" not in seen[2] and {"crate", "ball"} <= seen[2]
    assert "pole" in seen[3] and seen[4] == {"dome"} and "crate" not in seen[5]
    assert not {"ghost", "glass", "behind"} & set().union(*seen)
    vis = np.asarray(camera.visible(mx.geom_matid, mx.mat_rgba, rgba))
    scene = (np.asarray(d.geom_xpos), np.asarray(d.geom_xmat), size, vis, np.broadcast_to(K, (len(cams), 3, 3)),
             np.asarray(cams))
    same = _assert_same_hits(zoo["m"], scene, dist, gid, ref_dist, ref_gid, ZOO_W)
    same = same.reshape(depth.shape)
    np.testing.assert_array_equal(depth[~same & (ref_depth == 0)], 0.0)
    assert np.abs(image.astype(int) - ref_image)[same].max() <= 1          # shading rounds alike
    for w in range(len(cams)):                                              # and is the documented one
        pos, mat, sz, _, k, cam = (np.asarray(a[w], np.float64) for a in scene)
        colour, edge = _lambert64(zoo["m"], pos, mat, sz, rgba[w], k, cam, ref_dist[w], ref_gid[w], ZOO_W)
        lit = same[w].reshape(-1) & ~edge
        assert np.abs(image[w].reshape(-1, 3)[lit].astype(float) - colour[lit]).max() <= 1, w
        assert np.all(image[w].reshape(-1, 3)[ref_gid[w] < 0] == 0)
    # Culling does its job: far fewer candidate ray-primitive tests than every non-plane geom at every pixel.
    non_plane = int(np.sum(zoo["m"].geom_type != mujoco.mjtGeom.mjGEOM_PLANE))
    assert hits["active_tests"] < 0.5 * non_plane * gid.size, hits["active_tests"]


def test_env_observe_renders_each_world_as_mjx_ray_does(goal_env):
    n = 8
    state = goal_env.reset(jax.random.PRNGKey(3), np.arange(n) % 10, np.arange(n),
                           variation={"kind": "camera", "level": 15})
    obs = jax.device_get(goal_env.observe(state))
    core, K = goal_env.core, goal_env.core.cam.intrinsics()

    def world(d, fields):                       # the world's model with its burners drawn as observe does
        return core.world_model(fields.replace(geom_rgba=core.lit_rgba(d, fields.geom_rgba)))
    ref = jax.jit(jax.vmap(lambda d, f, cam: camera.render_mjx_ray(world(d, f), d, K, cam, SIZE, SIZE)))
    image, depth = jax.device_get(ref(state.data, state.model, state.cam_to_base))
    close = np.abs(obs["depth"] - depth) <= 2e-6 * depth       # same geom, float32 rounding (as above)
    assert np.mean(close) >= 0.99, np.mean(close)
    assert np.abs(obs["image"].astype(int) - image)[close].max() <= 1


def test_caster_names_the_geoms_it_cannot_render_and_the_input_of_the_wrong_shape():
    m = mujoco.MjModel.from_xml_string(PLANE_AND_BOX.replace('type="box"', 'type="cylinder"'))
    with pytest.raises(ValueError, match=r"geoms \[1\].*CYLINDER"):
        camera.geom_order(m)
    mx = mjx.put_model(mujoco.MjModel.from_xml_string(PLANE_AND_BOX))
    d = jax.tree_util.tree_map(lambda x: x[None], mjx.kinematics(mx, mjx.make_data(mx)))
    with pytest.raises(ValueError, match="geom_rgba has shape"):
        camera.render_batch(mx, d, np.eye(3), np.eye(4)[None], 8, 8, geom_rgba=np.ones((1, 2, 4)))
