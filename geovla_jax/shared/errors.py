"""Every error the package raises on purpose, under one base class.

Why one module: a caller (a training script, the policy server, a sweep harness) can catch
`GeoVLAError` to tell "the input or setup is wrong, and the message says what to fix" from a bug.
Each class also derives from the builtin it was before (ValueError, RuntimeError), so existing
`except ValueError` code keeps working. Messages name the field, file, tensor or shape at fault.
"""

from __future__ import annotations


class GeoVLAError(Exception):
    """Base of the package's deliberate errors."""


class ConfigError(GeoVLAError, ValueError):
    """The configuration cannot run as given; the message names the field to set."""


class MeshError(ConfigError):
    """The configured mesh does not fit the devices or the batch."""


class CheckpointError(GeoVLAError, ValueError, RuntimeError):
    """A checkpoint (GeoVLA/orbax or OpenVLA/safetensors) is missing, incomplete, or does not fit the model."""


class StorageError(GeoVLAError, OSError):
    """The work dir or a checkpoint could not be written (a full disk, a read-only or vanished directory);
    the message names the path and the newest checkpoint left intact."""


class DatasetError(GeoVLAError, ValueError):
    """A dataset cannot feed the model; the message names the dataset and feature at fault."""


class EpisodeFormatError(GeoVLAError, ValueError):
    """An episode handed to the RLDS writer or the in-memory source does not match the expected layout."""


class BatchError(GeoVLAError, ValueError):
    """A batch does not match the contract of geovla_jax.shared.batch; the message names the key at fault."""


class ObservationError(GeoVLAError, ValueError):
    """An observation does not match `GeoVLAPolicy.act`'s contract; the message names the key at fault."""


class NonFiniteError(GeoVLAError, RuntimeError):
    """Too many consecutive training steps produced non-finite loss or gradients."""


class DataOrderError(GeoVLAError, ValueError):
    """A resumed run would read its data in another order than the run it continues (dataset or mixture changed)."""
