"""The viser viewer, headless: start it, fetch the page and the scene it streams, move its controls, stop it."""

import asyncio
import dataclasses
import os
import urllib.request

import numpy as np
import pytest

import vggt3_jax

viser = pytest.importorskip("viser", reason="the viewer extra (viser) is not installed: pip install -e '.[view]'")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EXAMPLE = os.path.join(ROOT, "vggt3_jax", "demo", "example")


def _scene_messages(port: int) -> list[dict]:
    """Everything a browser receives on connecting: viser's frames (zstd msgpack + raw buffers), decoded."""
    import msgspec
    import websockets
    import zstandard

    async def grab():
        frames = []
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None) as ws:
            while not frames or b"ReplayDoneMessage" not in zstandard.ZstdDecompressor().decompress(
                    frames[-1][16:16 + int.from_bytes(frames[-1][8:16], "little")],
                    max_output_size=int.from_bytes(frames[-1][:8], "little")):
                frames.append(await asyncio.wait_for(ws.recv(), 30))
        return frames

    out = []
    for raw in asyncio.run(grab()):
        n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
        inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + c], max_output_size=n))
        for m in inner["messages"]:
            m["_buffers"] = inner["binaryBufferLengths"]
        out += inner["messages"]
    return out


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    model = vggt3_jax.load_model("demo")
    rec = vggt3_jax.reconstruct(model, EXAMPLE)
    moved = rec.extrinsic.copy()
    moved[:, :, 3] += 0.5  # stands in for the cameras before bundle adjustment: the toggle must show them
    out = str(tmp_path_factory.mktemp("view") / "rec")
    dataclasses.replace(rec, cameras_before_ba=(moved, rec.intrinsic)).save(out)
    return out


def test_viewer_serves_the_page_the_scene_and_its_controls(folder, capsys):
    from vggt3_jax.cli.viewer import serve

    server, view = serve(folder, port=0, block=False)
    try:
        port = server.get_port()
        assert f"viewer at http://127.0.0.1:{port}" in capsys.readouterr().out  # the real (bound) address
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=30).read()
        assert b"<html" in page[:1000].lower()
        msgs = _scene_messages(port)
        cloud = [m for m in msgs if m["type"] == "PointCloudMessage" and m["name"] == "/points"]
        assert len(cloud) == 1
        points = cloud[0]["props"]["points"]
        shown = cloud[0]["_buffers"][points["__binary_index"]] // 6  # float16 xyz
        rec = view.rec
        assert shown == len(rec.points(50.0)[0]) > 0  # the p50 cloud, as saved
        frusta = [m for m in msgs if m["type"] == "CameraFrustumMessage"]
        assert len(frusta) == 8 and all(m["props"]["_image_data"] is not None for m in frusta)
        labels = {m["props"].get("label") for m in msgs if m["type"].startswith("Gui") and "props" in m}
        assert {"confidence percentile", "points from frames", "points from", "point size", "show cameras",
                "cameras"} <= labels
        drawn = [m["props"]["_markdown"] for m in msgs if m["type"] == "GuiMarkdownMessage"]
        assert any(f"{shown:,}" in d and "points drawn" in d for d in drawn)  # the count, in the page
        view.percentile.value = 90  # the controls redraw (what a browser's slider does through viser)
        assert view.draw_points() == len(rec.points(90.0)[0]) < shown
        view.frames.value = rec.names[3]
        _, _, idx = rec.points(90.0, with_index=True)
        assert view.draw_points() == int((idx[:, 0] == 3).sum())
        refined = view.rec.extrinsic.copy()
        view.cameras.value = "predicted"
        assert np.allclose(view.rec.extrinsic[:, :, 3], refined[:, :, 3] + 0.5, atol=1e-6)
    finally:
        server.stop()


def test_the_first_view_is_the_first_camera_backed_off(folder):
    from vggt3_jax.cli.viewer import first_view, open_scene

    rec, _ = open_scene(folder)
    centre = np.array([0.1, -0.2, 0.3])
    pose = first_view(rec, centre, back_off=0.5)
    w2c = rec.extrinsic[0]
    cam = -w2c[:, :3].T @ w2c[:, 3]  # camera 0's centre in the world
    axis = pose["look_at"] - pose["position"]
    assert np.allclose(axis / np.linalg.norm(axis), w2c[2, :3], atol=1e-6)  # looking along its optical axis
    assert np.isclose(np.linalg.norm(axis), 1.5 * pose["distance"])
    assert np.allclose(pose["position"] + centre, cam - 0.5 * pose["distance"] * w2c[2, :3], atol=1e-6)
    assert np.allclose(pose["up"], -w2c[1, :3]) and np.isclose(pose["distance"], np.median(rec.view_depth(0)))


def test_view_command_refuses_a_folder_without_predictions(tmp_path, capsys):
    from vggt3_jax.cli import infer as cli

    assert cli.main(["view", str(tmp_path)]) == 2
    assert "no predictions/" in capsys.readouterr().err
