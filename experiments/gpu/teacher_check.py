"""The default teacher's own paths against kornia's on one device (step 5 of check.sh).

``AlikedLightGlue`` computes ALIKED step by step (``teachers/aliked_dense.py``,
``teachers/aliked_keypoints.py``, ``teachers/aliked_sparse.py``) and runs LightGlue on a batch's
pairs packed
(``teachers/lightglue_packed.py``); the tests check both against kornia on the CPU. This
script checks them on the device it is given, on Motorcycle crops, and times the teacher
against kornia's plain path (``ALIKED.forward``, then ``LightGlue.forward`` pair by pair):

    python experiments/gpu/teacher_check.py --device cuda --size 256 512 --out OUT/teacher_check.md
"""

from __future__ import annotations

import argparse
import statistics
import time
import types
from pathlib import Path

import numpy as np
import torch
from skimage import data

from icg_lightning.teachers import AlikedLightGlue, LocalFeatures, Teacher
from icg_lightning.utils import flush_denormals, keep_freed_memory


def kornia_detect(self: AlikedLightGlue, images: torch.Tensor) -> list[LocalFeatures]:
    """kornia's ``ALIKED.forward`` as the teacher's ``detect`` (no interest maps: not timed)."""
    return [
        LocalFeatures(f.keypoints, f.keypoint_scores, f.descriptors, None)
        for f in self.detector(images)
    ]


def crops(device: torch.device, height: int, width: int, pairs: int) -> tuple:
    left, right, _ = data.stereo_motorcycle()

    def tensor(image: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(image).permute(2, 0, 1)[None].float().div(255).to(device)

    left, right = tensor(left), tensor(right)
    tops = np.linspace(0, left.shape[-2] - height, pairs).astype(int)
    lefts = np.linspace(0, left.shape[-1] - width, pairs).astype(int)
    cut = [(int(t), int(s)) for t, s in zip(tops, lefts)]
    return (
        torch.cat([left[..., t : t + height, s : s + width] for t, s in cut]),
        torch.cat([right[..., t : t + height, s : s + width] for t, s in cut]),
    )


def timed(fn, device: torch.device, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        start = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--size", type=int, nargs=2, default=[256, 512])
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    keep_freed_memory()  # the entry points' CPU settings (no effect on a GPU's own memory)
    flush_denormals()
    device = torch.device(args.device)
    left, right = crops(device, *args.size, args.pairs)
    ours = AlikedLightGlue(max_keypoints=512).to(device)
    plain = AlikedLightGlue(max_keypoints=512).to(device)
    plain.detect = types.MethodType(kornia_detect, plain)
    plain.match_pairs = types.MethodType(Teacher.match_pairs, plain)  # kornia, pair by pair

    lines = [
        f"# Teacher paths on `{device}` ({torch.cuda.get_device_name() if device.type == 'cuda' else 'cpu'})",
        "",
    ]
    with torch.no_grad():
        images = ours.prepare(torch.cat([left, right]))
        mine, theirs = ours.detect(images), plain.detect(images)
        counts = [len(f.keypoints) for f in mine]
        same_counts = counts == [len(f.keypoints) for f in theirs]
        kp = (
            max(float((a.keypoints - b.keypoints).abs().max()) for a, b in zip(mine, theirs))
            if same_counts
            else float("nan")
        )
        desc = (
            max(float((a.descriptors - b.descriptors).abs().max()) for a, b in zip(mine, theirs))
            if same_counts
            else float("nan")
        )
        b = args.pairs
        pairs = [(mine[i], mine[b + i]) for i in range(b)]
        size = tuple(images.shape[-2:])
        packed = ours.match_pairs(pairs, size)
        single = [ours.match(f0, f1, size) for f0, f1 in pairs]
        assignment = max(float((p - s).abs().max()) for p, s in zip(packed, single))
        t_ours = timed(lambda: ours(left, right), device, args.repeats)
        t_plain = timed(lambda: plain(left, right), device, args.repeats)
    lines += [
        f"- {args.pairs} pairs of {args.size[0]}x{args.size[1]} Motorcycle crops; keypoints per image {counts}",
        f"- detection against kornia's `ALIKED.forward`: same counts {same_counts}, keypoints within {kp:.2e} px, descriptors within {desc:.2e}",
        f"- packed LightGlue against kornia's `LightGlue.forward` per pair: assignment within {assignment:.2e}",
        f"- whole teacher, median of {args.repeats}: this {t_ours:.4f} s, kornia's plain path {t_plain:.4f} s",
    ]
    text = "\n".join(lines) + "\n"
    print(text)  # noqa: T201
    if args.out:
        args.out.write_text(text)


if __name__ == "__main__":
    main()
