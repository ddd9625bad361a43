"""The slim tiny config of every test that compiles a whole train step.

`configs/libero.py:tiny` with one or two layers per stack (every code path kept). The tests that train
use exactly this config and the same batch size, so the persistent XLA cache (conftest.py) compiles
the init and the step once for all of them, the train.py subprocesses of the fault tests included.
"""

OVERRIDES = {
    "model.vlm.dino.depth": 2, "model.vlm.siglip.depth": 2, "model.vlm.llm.depth": 1,
    "model.pen.cross_layers": 1, "model.pen.self_layers": 1, "model.dit.depth": 1,
    "diffusion.repeated_steps": 2,
}


def slim_tiny_config():
    from geovla_jax.configs import libero

    config = libero.get_config("tiny")
    config.update_from_flattened_dict(OVERRIDES)
    return config


def cli_flags() -> list[str]:
    """The same overrides as train.py flags."""
    return [f"--config.{k}={v}" for k, v in OVERRIDES.items()]


def fake_devices_flags(devices: int) -> str:
    """XLA_FLAGS for a subprocess on `devices` fake CPU devices: the environment's flags (conftest.py's cheap
    compile settings among them) and the device count."""
    import os

    return f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}".strip()
