"""The Panda sets a book onto and under the shelf's board (libero_90 86 and 89, STUDY_SCENE4) with its hand rolled.

Held upright, the hand box reaches 12.3 cm above the grip site and the shelf's compartments are 12 cm tall: the
box met the board's front edge and the book stopped outside the region (0/50 in both tasks). Its own file, so
that the scene's compile runs beside the other Panda tests under `pytest -n auto --dist loadfile`."""

import jax
import numpy as np

from geovla_jax.sim import env as env_lib, expert

TASKS, INITS = (86, 89), (0, 1)


def test_a_book_goes_onto_and_under_the_shelf_board_with_the_hand_rolled_out_of_the_front():
    env = env_lib.make_env("libero_90", image_size=32, robot="panda")
    state = env.reset(jax.random.PRNGKey(0), list(TASKS), list(INITS))
    core = env.core_of(state.scene)
    shelf = np.asarray(state.task.goal_body[:, 0])
    assert np.asarray(state.task.goal_front[:, 0]).all()           # both regions are reached from the front
    es, act = expert.init(jax.random.PRNGKey(1), len(TASKS)), expert.policy(core)
    grip_site = jax.jit(jax.vmap(core.grip_site))
    success = np.zeros(len(TASKS), bool)
    lean_inside = np.zeros(len(TASKS))        # the hand's lean while the grip site is inside the shelf's front
    for _ in range(env.max_steps()):
        action, es = act(state, es)
        state = env.step(state, action)
        site, mat = (np.asarray(v) for v in grip_site(state.data))
        shelf_pos = np.asarray(state.data.xpos)[np.arange(len(TASKS)), shelf]
        shelf_mat = np.asarray(state.data.xmat)[np.arange(len(TASKS)), shelf]
        front = -shelf_mat[:, :, 1]                                  # the fixture's front is its local -y
        depth = np.einsum("wi,wi->w", shelf_pos - site, front)      # > 0: the site is behind the front plane
        inside = (depth + 0.1 > 0) & (site[:, 2] < shelf_pos[:, 2] + 0.3)   # the shelf: 0.1 m half deep, 0.3 m tall
        lean = np.arccos(np.clip(-mat[:, 2, 2], -1.0, 1.0))          # 0: the fingers point straight down
        lean_inside = np.where(inside, np.maximum(lean_inside, lean), lean_inside)
        success |= np.asarray(env.success(state))
        if success.all():
            break
    assert success.all(), success
    # the wrist stood out of the front, the fingers pointing into the shelf, as the book went under the board
    assert (lean_inside > 0.6).all(), lean_inside
