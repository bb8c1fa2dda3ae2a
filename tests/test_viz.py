"""The .rrd written by ``vo-run --rerun save`` is read back and holds the documented entities."""

from __future__ import annotations

from pathlib import Path

import pytest

from vo.cli.entry_points import _launch

FRAMES = 24
ENTITIES = {
    "/world": set(),
    "/world/camera": {"Transform3D:translation", "Transform3D:mat3x3"},
    "/world/camera/image": {"Pinhole:image_from_camera", "EncodedImage:blob"},
    "/world/camera/depth": {"Pinhole:image_from_camera", "DepthImage:buffer"},
    "/world/trajectory/est": {"LineStrips3D:strips"},
    "/world/trajectory/gt": {"LineStrips3D:strips"},
    "/world/map": {"Points3D:positions"},
    "/plots/fps": {"Scalars:scalars"},
    "/plots/in_view": {"Scalars:scalars"},
    "/plots/photometric_error": {"Scalars:scalars"},
    "/plots/scale": {"Scalars:scalars"},
}


def _vo_run_synthetic(root: Path, *args: str) -> int:
    return _launch("vo.cli.run", ["--dataset", "synthetic", "--root", str(root), "--seq", "01", "--synthetic-frames",
                                  str(FRAMES), "--rerun", "save", "--no-progress", *args])


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vo.data.synth import ensure_sequence

    return ensure_sequence(tmp_path_factory.mktemp("synth"), "01", frames=FRAMES, progress=False)


@pytest.fixture(scope="module")
def rrd(synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("run") / "out"
    assert _vo_run_synthetic(synth_root, "--out", str(out), "rerun.map_every=1") == 0
    return out / "01.rrd"


def test_rrd_holds_the_entities_on_frame_and_time_timelines(rrd: Path) -> None:
    from rerun.chunk import RrdReader

    reader = RrdReader(rrd)
    columns: dict[str, set[str]] = {}
    timelines: dict[str, set[str]] = {}
    static: dict[str, bool] = {}
    rows: dict[str, int] = {}
    for chunk in reader.stream():
        path = chunk.entity_path
        columns.setdefault(path, set()).update(chunk.to_record_batch().schema.names)
        timelines.setdefault(path, set()).update(chunk.timeline_names)
        static[path] = static.get(path, True) and chunk.is_static
        if not chunk.is_static:
            rows[path] = rows.get(path, 0) + chunk.num_rows
    for path, expected in ENTITIES.items():
        assert path in columns, f"{path} missing from {sorted(columns)}"
        assert expected <= columns[path], (path, columns[path])
    assert "ViewCoordinates:xyz" in columns["/world"] and static["/world"]
    assert static["/world/trajectory/gt"]
    for path in ("/world/camera", "/world/camera/image", "/world/camera/depth", "/plots/fps", "/plots/in_view"):
        assert {"frame", "time"} <= timelines[path]
        assert rows[path] == FRAMES
    assert len(reader.blueprints()) == 1 and reader.recordings()[0].application_id == "ddvo-vo"


def test_rrd_is_moved_to_rerun_file_when_asked(synth_root: Path, tmp_path: Path) -> None:
    target = tmp_path / "views" / "run.rrd"
    out = tmp_path / "out"
    assert _vo_run_synthetic(synth_root, "--max-frames", "6", "--rerun-file", str(target), "--out", str(out)) == 0
    assert target.stat().st_size > 1000 and not (out / "01.rrd").exists()


def test_rerun_live_streams_to_a_viewer_url(synth_root: Path, tmp_path: Path) -> None:
    """``--rerun live --rerun-url``: the frames reach a gRPC server (``rerun --save``: the rerun
    CLI listening for SDK connections and streaming what it receives to an .rrd, no window)."""
    import os
    import shutil
    import signal
    import socket
    import subprocess
    import sys
    import time

    from rerun.chunk import RrdReader

    cli = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if cli is None:
        pytest.skip("the rerun CLI of rerun-sdk is not installed beside this Python")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    received = tmp_path / "received.rrd"
    # Its own process group: the `rerun` entry point starts the native viewer binary as a child,
    # and both must go when the test ends.
    server = subprocess.Popen([cli, "--save", str(received), "--port", str(port)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        out = tmp_path / "out"
        assert _launch("vo.cli.run", ["--dataset", "synthetic", "--root", str(synth_root), "--seq", "01",
                                      "--synthetic-frames", str(FRAMES), "--max-frames", "6", "--rerun", "live",
                                      "--rerun-url", f"rerun+http://127.0.0.1:{port}/proxy", "--no-progress",
                                      "--out", str(out)]) == 0
        assert not list(out.glob("*.rrd"))  # live mode writes no file of its own
        frames: set[str] = set()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if received.exists():
                chunks = list(RrdReader(received).stream())
                frames = {c.entity_path for c in chunks}
                if {"/world/camera", "/world/camera/image", "/plots/fps"} <= frames:
                    break
            time.sleep(0.2)
    finally:
        # It ignores SIGTERM while a client may still come; the file is streamed as it arrives.
        os.killpg(server.pid, signal.SIGKILL)
        server.wait(timeout=10)
    assert {"/world", "/world/camera", "/world/camera/image", "/world/camera/depth", "/plots/fps"} <= frames
