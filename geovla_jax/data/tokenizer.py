"""Instruction -> prompt token ids, as OpenVLA feeds its Llama-2 (and a byte tokenizer for tiny configs).

Sequence layout (docs/architecture.md §5), identical in training and at inference:
  [BOS] + tokens("In: What action should the robot take to {instruction.lower()}?\\nOut:") + suffix + [EOS]
- SentencePiece (a checkpoint's Llama `tokenizer.model`): suffix = the empty-space piece "▁" (id 29871 in
  Llama-2), which OpenVLA appends after the prompt; EOS closes the sequence, so the
  cognition feature (hidden state at the last real token) sits on EOS. pad = the config's pad id
  (32000: OpenVLA's added pad token) or, from a bare path, the vocabulary size.
- Byte tokenizer (no checkpoint): 0 unk, 1 BOS, 2 EOS, byte b -> b + 3, pad 259 (or the config's pad id,
  e.g. 32000 for a random-init paper-size model); no suffix.
`encode_batch` right-pads to max_len; a longer sequence is cut at max_len (BOS kept, the tail and EOS
dropped) with one logged warning, or raises if truncate=False.
"""

from __future__ import annotations

import logging
import os

import numpy as np

OPENVLA_PROMPT = "In: What action should the robot take to {instruction}?\nOut:"
SPACE_PIECE = "\u2581"  # SentencePiece's word-boundary marker; Llama-2 id 29871

log = logging.getLogger(__name__)


class PromptTokenizer:
    """Shared prompt formatting, padding and truncation; subclasses provide `_encode_text`."""

    bos_id: int
    eos_id: int
    pad_id: int
    suffix: tuple = ()

    def __init__(self, prompt_template: str = OPENVLA_PROMPT, append_eos: bool = True):
        if "{instruction}" not in prompt_template:
            raise ValueError(f"prompt_template must contain '{{instruction}}', got {prompt_template!r}")
        self.prompt_template = prompt_template
        self.append_eos = append_eos
        self._warned = False
        self._cache: dict[str, tuple] = {}

    def _encode_text(self, text: str) -> list[int]:
        raise NotImplementedError

    def prompt(self, instruction: str) -> str:
        return self.prompt_template.format(instruction=instruction.strip().lower())

    def encode_instruction(self, instruction: str) -> tuple:
        """Full id sequence for one instruction (cached: datasets repeat few instructions)."""
        seq = self._cache.get(instruction)
        if seq is None:
            ids = [self.bos_id, *self._encode_text(self.prompt(instruction)), *self.suffix]
            seq = self._cache[instruction] = tuple(ids + [self.eos_id] if self.append_eos else ids)
        return seq

    def encode_batch(self, instructions, max_len: int, truncate: bool = True):
        """instructions: list[str] (or bytes) -> (ids int32 [B, max_len], mask bool [B, max_len])."""
        ids = np.full((len(instructions), max_len), self.pad_id, np.int32)
        mask = np.zeros((len(instructions), max_len), np.bool_)
        for row, text in enumerate(instructions):
            if isinstance(text, bytes):
                text = text.decode("utf-8")
            seq = self.encode_instruction(text)
            if len(seq) > max_len:
                if not truncate:
                    raise ValueError(f"tokenizer: instruction {text!r} needs {len(seq)} tokens, max_len is {max_len}")
                if not self._warned:
                    log.warning("tokenizer: instruction %r needs %d tokens; truncated to max_len=%d",
                                text, len(seq), max_len)
                    self._warned = True
                seq = seq[:max_len]
            ids[row, :len(seq)] = seq
            mask[row, :len(seq)] = True
        return ids, mask


class ByteTokenizer(PromptTokenizer):
    """UTF-8 bytes as tokens (ids b + 3), for tiny configs with no checkpoint."""

    bos_id, eos_id, unk_id = 1, 2, 0
    vocab_size = 259

    def __init__(self, pad_id: int = 259, **kwargs):
        super().__init__(**kwargs)
        if 1 <= pad_id < self.vocab_size:
            raise ValueError(f"tokenizer: byte tokenizer cannot pad with {pad_id}: ids 1..258 are BOS/EOS/bytes")
        self.pad_id = int(pad_id)

    def _encode_text(self, text: str) -> list[int]:
        return [b + 3 for b in text.encode("utf-8")]

    def decode(self, ids) -> str:
        return bytes(int(i) - 3 for i in ids if 3 <= int(i) < 259).decode("utf-8", errors="replace")


class SentencePieceTokenizer(PromptTokenizer):
    """A Llama-style SentencePiece model (`tokenizer.model`), encoding as HF's LlamaTokenizer does.

    From a file, or from the model's bytes (`model_proto`, as a GeoVLA checkpoint stores it).
    """

    def __init__(self, model_file: str | None = None, pad_id: int | None = None, *, model_proto: bytes | None = None,
                 **kwargs):
        import sentencepiece as spm

        super().__init__(**kwargs)
        if model_proto is not None:
            self.sp = spm.SentencePieceProcessor(model_proto=model_proto)
        elif model_file is None or not os.path.isfile(model_file):
            raise FileNotFoundError(f"tokenizer: no SentencePiece model at {model_file}")
        else:
            self.sp = spm.SentencePieceProcessor(model_file=model_file)
        self.vocab_size = self.sp.get_piece_size()
        self.bos_id, self.eos_id = self.sp.bos_id(), self.sp.eos_id()
        if self.bos_id < 0 or self.eos_id < 0:
            raise ValueError(f"tokenizer: {model_file} defines no BOS/EOS ids (bos={self.bos_id}, eos={self.eos_id})")
        self.pad_id = self.vocab_size if pad_id is None else int(pad_id)
        space = self.sp.piece_to_id(SPACE_PIECE)
        self.suffix = (space,) if space != self.sp.unk_id() else ()

    def _encode_text(self, text: str) -> list[int]:
        return list(self.sp.encode(text))

    def decode(self, ids) -> str:
        return self.sp.decode([int(i) for i in ids if 0 <= int(i) < self.vocab_size])


def make_tokenizer(vlm_config_or_path, *, prompt_template: str = OPENVLA_PROMPT,
                   append_eos: bool = True, model_proto: bytes | None = None) -> PromptTokenizer:
    """Tokenizer for a VLM config (its checkpoint's tokenizer.model, else bytes) or a path.

    A path may be a `tokenizer.model` file or a checkpoint directory holding one. With a config, the
    pad id is `llm.pad_id` and every id the tokenizer can emit must fit `llm.vocab_size`; `model_proto`
    (a SentencePiece model's bytes, e.g. from a GeoVLA checkpoint's assets) takes the place of the file.
    """
    kwargs = dict(prompt_template=prompt_template, append_eos=append_eos)
    if isinstance(vlm_config_or_path, (str, os.PathLike)):
        path = os.fspath(vlm_config_or_path)
        model = os.path.join(path, "tokenizer.model") if os.path.isdir(path) else path
        return SentencePieceTokenizer(model, **kwargs)
    vlm = vlm_config_or_path
    llm = vlm.llm
    checkpoint = vlm.get("checkpoint", "") if hasattr(vlm, "get") else getattr(vlm, "checkpoint", "")
    if model_proto is not None:
        tok = SentencePieceTokenizer(pad_id=llm.pad_id, model_proto=model_proto, **kwargs)
    elif checkpoint and str(checkpoint).lower() != "none":   # "" / "none" = random init, no tokenizer.model
        tok = SentencePieceTokenizer(os.path.join(checkpoint, "tokenizer.model"), pad_id=llm.pad_id, **kwargs)
    else:
        tok = ByteTokenizer(pad_id=llm.pad_id, **kwargs)
    if max(tok.vocab_size, tok.pad_id + 1) > llm.vocab_size:
        raise ValueError(f"tokenizer: ids up to {max(tok.vocab_size - 1, tok.pad_id)} do not fit "
                         f"llm.vocab_size={llm.vocab_size}")
    return tok


def config_tokenizer(config, model_proto: bytes | None = None) -> PromptTokenizer:
    """The prompt tokenizer a config names: its VLM's (`model.vlm`) with `data.prompt_template`, or the
    SentencePiece model `model_proto` (a saved run's stored one: `checkpoints.checkpoint_tokenizer`)."""
    return make_tokenizer(config.model.vlm, prompt_template=config.data.prompt_template, model_proto=model_proto)
