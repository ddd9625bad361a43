"""Damage done to the TFRecord shards of a toy RLDS dataset, as a disk, a copy or a writer does it:
a flipped byte, a file cut short, an episode rewritten with fields of the wrong length or an image that
does not decode. Records are framed as TFRecord frames them: length (8 bytes), its CRC (4), data, CRC (4).
"""

from __future__ import annotations

import glob
import os
import struct


def shards(dataset_dir) -> list[str]:
    return sorted(glob.glob(os.path.join(str(dataset_dir), "*.tfrecord-*")))


def record_offsets(shard) -> list[tuple[int, int]]:
    """(offset of its data, its length) of every record of a shard, from the framing alone."""
    data, out, at = open(shard, "rb").read(), [], 0
    while at < len(data):
        (length,) = struct.unpack("<Q", data[at:at + 8])
        out.append((at + 12, length))
        at += 12 + length + 4
    return out


def flip_byte(shard, record: int) -> None:
    """One byte in the middle of record `record`'s data flipped: its CRC no longer matches."""
    offset, length = record_offsets(shard)[record]
    raw = bytearray(open(shard, "rb").read())
    raw[offset + length // 2] ^= 0xFF
    open(shard, "wb").write(bytes(raw))


def truncate(shard, record: int) -> None:
    """The shard cut in the middle of record `record` (as an interrupted copy leaves it)."""
    offset, length = record_offsets(shard)[record]
    with open(shard, "r+b") as f:
        f.truncate(offset + length // 2)


def edit_record(shard, record: int, edit) -> None:
    """Rewrite the shard with record `record` replaced by `edit(tf.train.Example)` (edited in place)."""
    import tensorflow as tf

    records = [r.numpy() for r in tf.data.TFRecordDataset(shard)]
    example = tf.train.Example.FromString(records[record])
    edit(example)
    records[record] = example.SerializeToString()
    with tf.io.TFRecordWriter(shard) as writer:
        for r in records:
            writer.write(r)


def drop_last_image(example) -> None:
    """The episode keeps T actions but only T-1 images."""
    del example.features.feature["steps/observation/image"].bytes_list.value[-1]


def garbage_image(step: int):
    """The image of step `step` replaced by bytes that start like a JPEG and decode to nothing."""
    def edit(example):
        example.features.feature["steps/observation/image"].bytes_list.value[step] = b"\xff\xd8\xff\xe0garbage"
    return edit
