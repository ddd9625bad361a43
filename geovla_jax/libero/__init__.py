"""LIBERO itself (robosuite 1.4 + MuJoCo 2.3.7 in its own venv): its demonstrations re-rendered with depth
for training, and evaluation on its own tasks through the policy server.

Two processes, two venvs. What runs in LIBERO's venv imports numpy, the standard library, h5py, robosuite
and LIBERO only, plus the numpy-only modules serving/client.py, serving/strategies.py, evaluation/reports.py
and shared/files.py (tests/test_libero_frames.py checks the import graph; the bridge tests run it there):

  frames     the one mapping of actions, state, base and camera frames, depth, image orientation
  envs       a LIBERO task or a robosuite task (Lift) behind one interface: reset to a state, step,
             observe in our layout (images upright, metric depth, K, camera -> base, the state vector)
  demos      LIBERO's HDF5 demonstration layout (scripts/create_dataset.py): read, and write recordings
  replay     the re-render worker: one demonstration replayed -> frames (npz), no-ops dropped
  record     scripted demonstrations in LIBERO's layout (robosuite Lift; a libero_goal task)
  evaluate   the evaluation client: env processes, one batched server call per step, eval.py's tables
  progress   a progress bar on the standard library (LIBERO's venv has no tqdm)

In our venv (JAX, TensorFlow): `rerender`, the command that drives replay workers in LIBERO's venv and writes
our RLDS layout (data/rlds_writer.py). README.md, "LIBERO itself", has the commands.
"""
