"""Files a policy needs that live outside the params and the config, stored inside each checkpoint step.

Today that is the prompt tokenizer: OpenVLA ships a SentencePiece model beside its weights, and a
GeoVLA step directory must serve `GeoVLAPolicy.load` after the OpenVLA directory is gone. An asset is
JSON (base64 bytes + sha256), so it travels through orbax's JSON handler and is checked when read.
"""

from __future__ import annotations

import base64
import hashlib
import os

from geovla_jax.shared.errors import CheckpointError

TOKENIZER_ASSET = "tokenizer.model"


def file_asset(path: str) -> dict:
    """A small file as a JSON asset (base64 bytes and their sha256)."""
    with open(path, "rb") as f:
        raw = f.read()
    return {"base64": base64.b64encode(raw).decode("ascii"), "sha256": hashlib.sha256(raw).hexdigest(),
            "source": os.path.abspath(path)}


def asset_bytes(asset: dict, name: str = "asset") -> bytes:
    raw = base64.b64decode(asset["base64"])
    if hashlib.sha256(raw).hexdigest() != asset.get("sha256"):
        raise CheckpointError(f"checkpoint asset {name} is corrupt (sha256 mismatch)")
    return raw


def tokenizer_assets(vlm_config) -> dict:
    """{'tokenizer.model': asset} when the VLM's checkpoint dir has a SentencePiece model, else {}."""
    checkpoint = str(vlm_config.get("checkpoint", "") or "")
    path = os.path.join(checkpoint, TOKENIZER_ASSET)
    if checkpoint.lower() in ("", "none") or not os.path.isfile(path):
        return {}
    return {TOKENIZER_ASSET: file_asset(path)}


def checkpoint_tokenizer(config, assets: dict, where: str = "the checkpoint"):
    """The prompt tokenizer of a saved run: its stored SentencePiece model, else what the config names
    (bytes for random-init VLMs; the OpenVLA dir for checkpoints written before tokenizers were stored).
    where: the step directory, for the error when neither has the tokenizer."""
    from geovla_jax.data import tokenizer

    asset = assets.get(TOKENIZER_ASSET)
    proto = asset_bytes(asset, f"{where}/assets/{TOKENIZER_ASSET}") if asset else None
    checkpoint = str(config.model.vlm.get("checkpoint", "") or "")
    if proto is None and checkpoint.lower() not in ("", "none") and not os.path.isfile(
            os.path.join(checkpoint, TOKENIZER_ASSET)):
        raise CheckpointError(f"{where} stores no tokenizer (its assets have no {TOKENIZER_ASSET!r}) and its VLM's "
                              f"directory config.model.vlm.checkpoint={checkpoint!r} has no {TOKENIZER_ASSET} "
                              "either: the prompts cannot be tokenized as in training")
    return tokenizer.config_tokenizer(config, model_proto=proto)
