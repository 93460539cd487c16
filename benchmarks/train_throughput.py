"""Training throughput of every architecture at its default input (RGB-D 120 x 160, T = 3).

    .venv/bin/python benchmarks/train_throughput.py [--frames 480] [--epochs 2] [--batch 128]

Writes a synthetic tub (training/synthetic.py) to a temporary folder, runs `train()` on it
per architecture and prints samples/s (training windows per second: window assembly,
forward, backward, optimiser step; the mean over the epochs after the first, which warms
up the allocator), the frame decode rate, and each architecture's time relative to the
fastest. Numbers depend on the machine and on what else runs on it.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from mac_runtime.contract import make_input_spec
from training.architectures import ARCHITECTURES, count_parameters
from training.checkpoint import build_from_checkpoint, load_checkpoint
from training.dataset import FrameStore, scan_tubs
from training.synthetic import write_synthetic_tub
from training.train import TrainConfig, default_threads, train


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=480)
    parser.add_argument("--epochs", type=int, default=2)
    parser.add_argument("--batch", type=int, default=128)
    parser.add_argument("--threads", type=int, default=default_threads())
    parser.add_argument("--arch", action="append", help="default: all")
    args = parser.parse_args()
    names = args.arch or list(ARCHITECTURES)

    with tempfile.TemporaryDirectory() as folder:
        tub = write_synthetic_tub(Path(folder) / "tub", frames=args.frames)
        index = scan_tubs([tub], need_depth=True)
        spec = make_input_spec("NCTHW", 3, "rgbd")
        began = time.perf_counter()
        FrameStore(index, spec, range(index.frame_count), progress=False)
        decode_rate = index.frame_count / (time.perf_counter() - began)

        rows = []
        for name in names:
            result = train(
                TrainConfig(
                    data=[tub],
                    arch=name,
                    out=Path(folder) / f"{name}.pt",
                    epochs=args.epochs,
                    batch_size=args.batch,
                    patience=args.epochs + 1,
                    threads=args.threads,
                    progress=False,
                )
            )
            steady = result.history[2:] or result.history[1:]
            rate = sum(r.samples_per_s for r in steady) / len(steady)
            params = count_parameters(build_from_checkpoint(load_checkpoint(result.checkpoint)))
            rows.append((name, result.arch_kwargs["seq_len"], params, rate, result.samples_per_s))

    fastest = max(rate for *_, rate, _ in rows)
    print(
        f"training throughput, RGB-D 120x160, batch {args.batch}, {args.threads} threads, "
        f"{args.frames} frames; frame decode + preprocess {decode_rate:.0f} frames/s"
    )
    header = ("architecture", "T", "params", "samples/s", "all epochs", "x slower")
    print("{:<16} {:>2} {:>11} {:>10} {:>10} {:>8}".format(*header))
    for name, seq_len, params, rate, overall in rows:
        slower = fastest / rate
        print(
            f"{name:<16} {seq_len:>2} {params:>11,} {rate:>10.1f} {overall:>10.1f} {slower:>8.2f}"
        )


if __name__ == "__main__":
    main()
