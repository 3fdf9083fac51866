"""Reads every TensorBoard log under a directory with TensorBoard's own event reader and
prints {run: {tag: [[step, value], ...]}} as JSON (text records as strings).

Usage: python tb_read.py LOGDIR
"""
import json
import os
import sys

from tensorboard.backend.event_processing import event_accumulator


def read(logdir):
    runs = {}
    for root, _dirs, files in os.walk(logdir):
        if not any("tfevents" in f for f in files):
            continue
        acc = event_accumulator.EventAccumulator(
            root, size_guidance={event_accumulator.SCALARS: 0, event_accumulator.TENSORS: 0}
        )
        acc.Reload()
        tags = {}
        for tag in acc.Tags()["scalars"]:
            tags[tag] = [[e.step, e.value] for e in acc.Scalars(tag)]
        for tag in acc.Tags()["tensors"]:
            tags[tag] = [[e.step, e.tensor_proto.string_val[0].decode()] for e in acc.Tensors(tag)]
        runs[os.path.relpath(root, logdir)] = tags
    return runs


if __name__ == "__main__":
    json.dump(read(sys.argv[1]), sys.stdout)
