"""A video goes through the out-of-core loading (`load_images_to`, what `reconstruct(output_dir=)` and
`infer.py --out-of-core` use) one frame at a time: each frame is decoded, preprocessed and written
before the next is decoded, and no decoded frame outlives its turn (benchmarks/video_memory.py measures
the host memory of a 1,000-frame video)."""

import os
import weakref

import cv2
import numpy as np

from vggt3_jax.data import preprocess
from vggt3_jax.data.preprocess import load_images, load_images_to

FRAMES = 40


def _video(path) -> str:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 48))
    for i in range(FRAMES):
        writer.write(np.full((48, 64, 3), i * 5, np.uint8))
    writer.release()
    return str(path)


def test_out_of_core_loading_takes_a_video_frame_by_frame(tmp_path, monkeypatch):
    video, target = _video(tmp_path / "v.avi"), str(tmp_path / "images.npy")
    decoded, seen = [], []  # weak references to every decoded frame; per preprocessing: (alive, written)
    real_frames, real_prep = preprocess.video_frames, preprocess.preprocess_u8

    def frames(path, fps):
        for name, img in real_frames(path, fps):
            decoded.append(weakref.ref(img))
            yield name, img

    def prep(img, mode, size):
        parts = target + ".parts"
        written = len(os.listdir(parts)) if os.path.isdir(parts) else 0
        seen.append((sum(r() is not None for r in decoded), len(decoded), written))
        return real_prep(img, mode, size)

    monkeypatch.setattr(preprocess, "video_frames", frames)
    monkeypatch.setattr(preprocess, "preprocess_u8", prep)
    disk, names = load_images_to([video], target, size=28, fps=100.0)  # every frame sampled
    assert len(names) == len(disk) == FRAMES
    # frame k is preprocessed when k frames have been decoded and k - 1 written, with at most itself and
    # the one before alive (accumulating would keep all k)
    assert [(n, w) for _, n, w in seen] == [(k, k - 1) for k in range(1, FRAMES + 1)]
    assert max(alive for alive, _, _ in seen) <= 2
    monkeypatch.undo()
    images, _ = load_images(video, size=28, fps=100.0)
    np.testing.assert_array_equal(disk.read(0, FRAMES), images)  # the same inputs as in memory
