"""``hil report`` and the run animation: against a real short run and a synthetic run folder.

The real run (single-sail, 40 sim s, every process real) is shared by the tests of this
module; it writes its report itself, as ``hil run`` does by default. The synthetic folder
is written here from the run folder's documented format, with what a short clean run does
not have: faults, detections, LED commands, group metrics, more ticks than frames.
Truth for the checks: the run's own summary (computed by the launcher, apart from the
report's code), the eq. (4)–(5) light force, counted frames, the bytes of each PNG.
"""

from __future__ import annotations

import base64
import contextlib
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import cv2
import numpy as np
import pytest

from devices.icd import load_database
from hil import cli
from hil.animate import HEIGHT, WIDTH, animate, frame_indices
from hil.cli import format_log_line
from hil.report import (
    ReportError,
    build_report,
    bus_load_per_second,
    fault_timeline,
    fsw_estimates,
    light_drag_lift,
    load_run,
)

ROOT = Path(__file__).resolve().parent.parent
SINGLE = str(ROOT / "scenarios" / "single-sail.toml")
RUN_S = 100
AU_M = 149597870000.0
GM = 6.6742e-11 * 1.9891e30
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


# -- fixtures -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def real_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Path, str]]:
    """A real short run; `hil run` writes its report at the end. Yields (folder, stderr)."""
    out = tmp_path_factory.mktemp("report-run") / "run"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", SINGLE, "--set",
                             f"run.duration_s={RUN_S}", "--out", str(out)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            # Ctrl-C makes the launcher stop every process it started; then make sure.
            proc.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=30)
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 0, err
    yield out, err


def _encode(db: Any, name: str, **sig: float) -> bytes:
    msg = db.get_message_by_name(name)
    full: dict[str, float] = {s.name: 0 for s in msg.signals}
    full.update(sig)
    return bytes(msg.encode(full, scaling=True, strict=False))


def _line(t_s: float, bus: str, ident: int, data: bytes) -> str:
    return format_log_line(can.Message(timestamp=t_s, arbitration_id=ident, data=data,
                                       is_extended_id=False), bus)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A run folder in the documented format: two sails and a ball, 250 ticks, a dropped-
    frame fault on bus a (detected by an EMCY, recovered), a process death, LEDs on b,
    a group metric."""
    out = tmp_path_factory.mktemp("report-synthetic")
    n = 250
    out.joinpath("scenario.toml").write_text(
        "# synthetic\n[run]\nname = \"syn\"\nduration_s = 250.0\nframe_ms = 1000\n"
        "constants = \"paper\"\n[bus]\nbitrate = 1000000\ndata_bitrate = 4000000\n"
        "[[sail]]\nname = \"a\"\nreflectivity = 1.0\n[sail.fsw]\nbehaviour = \"hold-theta\"\n"
        "theta_deg = -35.0\n[[sail]]\nname = \"b\"\nreflectivity = 1.0\n"
        "[sail.led]\nintensity_w_sr = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\n"
        "[[ball]]\nname = \"ball\"\n"
        "[[fault]]\nkind = \"drop\"\nbus = \"a\"\nstart_s = 100.0\nend_s = 150.0\n")
    v0 = math.sqrt(GM / AU_M)
    w = v0 / AU_M
    header = ("sim_time_ns,body,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s,n_s,n_t,n_h,theta_deg,"
              "cone_deg,drag_m_s2,lift_m_s2,turning,sun_visible,sun_alpha_deg,sun_beta_deg,"
              "irradiance_w_m2,group_spread_m")
    rows = [header]
    for k in range(n):
        t = float(k)
        spread = 0.02 * t * t
        for body, along, theta in (("a", -0.01 * t * t, -35.0), ("b", 0.01 * t * t, 35.0),
                                   ("ball", 0.0, 90.0)):
            ph = w * t + along / AU_M
            x, y = AU_M * math.cos(ph), AU_M * math.sin(ph)
            vx, vy = -v0 * math.sin(ph), v0 * math.cos(ph)
            th = math.radians(theta)
            ns, nt = -math.cos(th), -math.sin(th)  # stored unturned, as the world does
            turning = 1 if body != "ball" and k % 7 == 0 else 0
            rows.append(f"{k * 1_000_000_000},{body},{x!r},{y!r},0.0,{vx!r},{vy!r},0.0,{ns!r},"
                        f"{nt!r},0.0,{theta},{abs(theta)},0.0,0.0,{turning},1,0.0,0.0,1361.0,"
                        f"{spread!r}")
    out.joinpath("telemetry.csv").write_text("\n".join(rows) + "\n")
    db = load_database()
    (out / "can").mkdir()
    a_lines, b_lines = [], []
    for k in range(n):
        a_lines.append(_line(k + 0.011, "a", 0x410, _encode(
            db, "FSW_Estimates", ThetaEst_deg=-35.0 + 0.01, SunDistEst_AU=1.0, Mode=3, ThetaValid=1,
            DistValid=1)))
        b_lines.append(_line(k + 0.011, "b", 0x410, _encode(
            db, "FSW_Estimates", ThetaEst_deg=35.0 + 0.01, SunDistEst_AU=1.0, Mode=3, ThetaValid=1,
            DistValid=1)))
        if k == 120:
            a_lines.append(_line(120.5, "a", 0x043, _encode(db, "ACT_Emcy", State=2,
                                                             ErrorCode=0x8130)))
        if k == 160:
            a_lines.append(_line(160.5, "a", 0x043, _encode(db, "ACT_Emcy", State=1,
                                                             ErrorCode=0)))
        if k == 0:
            b_lines.append(_line(0.002, "b", 0x0D0, _encode(
                db, "LED_Cmd", Mode=1, Pattern=0xFF, Intensity_pct=100.0)))
        if k == 60:
            b_lines.append(_line(60.002, "b", 0x0D0, _encode(db, "LED_Cmd", Mode=0)))
    (out / "can" / "a.log").write_text("\n".join(a_lines) + "\n")
    (out / "can" / "b.log").write_text("\n".join(b_lines) + "\n")
    out.joinpath("events.jsonl").write_text("\n".join(json.dumps(e) for e in (
        {"event": "run_start", "sim_time_ns": 0},
        {"event": "process_died", "name": "a-fsw", "exit_code": -9,
         "sim_time_ns": 200_000_000_000}))
        + "\n")
    out.joinpath("summary.json").write_text(json.dumps({
        "scenario": "synthetic", "outcome": "failed", "failure": "a-fsw died",
        "sim_seconds": 250.0, "wall_seconds": 10.0, "realtime_factor": 25.0, "frames": 250,
        "missed_deadlines": 2, "faults_fired": 1, "malformed_payloads": 0, "processes": [],
        "buses": {"a": {"frames": len(a_lines), "missed_barriers": 1, "fault_log": [
            {"t_ns": 100_000_000_000, "kind": "drop", "node": None, "arbitration_id": 176}]},
                  "b": {"frames": len(b_lines)}},
        "estimate_errors": {}, "final": {}}))
    return out


# -- helpers --------------------------------------------------------------------------------


def _embedded(page: Path) -> dict[str, bytes]:
    """data-file → decoded bytes of every embedded image (img src and video poster)."""
    text = page.read_text()
    found = {}
    for m in re.finditer(r'(?:src|poster)="data:image/png;base64,([A-Za-z0-9+/=]+)"\s+'
                         r'data-file="([^"]+)"', text):
        found[m[2]] = base64.b64decode(m[1])
    return found


def _assert_pngs_decode_and_are_embedded(run: Path) -> set[str]:
    pngs = sorted((run / "report").glob("*.png"))
    assert pngs
    for p in pngs:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        assert img is not None, p
        h, w = img.shape[:2]
        assert w >= 600 and h >= 300, (p, img.shape)
        # Not blank: many colours, and a real share of pixels off the background.
        packed = img.reshape(-1, 3).astype(np.uint32) @ np.array([1, 256, 65536], np.uint32)
        assert len(np.unique(packed)) > 30, p
        background = np.median(img.reshape(-1, 3), axis=0)
        assert np.mean(np.any(np.abs(img - background) > 40, axis=2)) > 0.01, p
    files = {p.relative_to(run).as_posix(): p.read_bytes() for p in pngs}
    embedded = _embedded(run / "report.html")
    assert set(embedded) == set(files)
    assert all(embedded[k] == files[k] for k in files)
    return set(files)


def _count_frames(path: Path) -> tuple[int, tuple[int, int]]:
    cap = cv2.VideoCapture(str(path))
    assert cap.isOpened(), path
    n, size = 0, (0, 0)
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            n += 1
            size = (frame.shape[1], frame.shape[0])
    finally:
        cap.release()
    return n, size


# -- the real run ---------------------------------------------------------------------------


@pytest.mark.system
def test_hil_run_writes_the_report_and_every_plot_is_on_the_page(real_run) -> None:  # type: ignore[no-untyped-def]
    run, err = real_run
    assert "hil run: report" in err and "Traceback" not in err
    files = _assert_pngs_decode_and_are_embedded(run)
    expected = {"orbits", "separation", "attitude", "light_force", "estimates", "bus_load",
                "deadlines", "faults", "animation_poster"}
    assert {Path(f).stem for f in files} == expected
    page = (run / "report.html").read_text()
    assert "no faults" in page
    assert 'src="report/animation.mp4"' in page
    assert "http://" not in page and "https://" not in page  # nothing from the network


@pytest.mark.system
def test_the_plotted_figures_agree_with_the_runs_own_summary(real_run) -> None:  # type: ignore[no-untyped-def]
    run, _ = real_run
    rd = load_run(run)
    s = rd.summary
    # The flight software's estimates, matched to truth by the report's own code.
    est = fsw_estimates(rd)["sail0"]
    err = est["theta_est_deg"] - est["theta_true_deg"]
    err = err[np.isfinite(err)]
    ref = s["estimate_errors"]["sail0"]["theta_deg"]
    assert len(err) == ref["n"]
    assert math.sqrt(float(np.mean(err**2))) == pytest.approx(ref["rms"], rel=1e-9, abs=1e-15)
    derr = est["dist_est_au"] - est["dist_true_au"]
    derr = derr[np.isfinite(derr)]
    dref = s["estimate_errors"]["sail0"]["sun_distance_au"]
    assert math.sqrt(float(np.mean(derr**2))) == pytest.approx(dref["rms"], rel=1e-9)
    # Bus load from the exact bit count of every logged frame = the arbiter's own figure.
    secs, load = bus_load_per_second(rd, "sail0")
    assert len(secs) == RUN_S
    # (the arbiter's figures are the whole run's: busy time over bus time, busiest second)
    assert float(np.mean(load)) == pytest.approx(s["buses"]["sail0"]["bus_load_mean"],
                                                 rel=1e-9)
    assert float(np.max(load)) == pytest.approx(s["buses"]["sail0"]["bus_load_max"],
                                                rel=1e-9)
    # Drag and lift as eq. (4)–(5) give them from the truth columns = what the world recorded.
    c = rd.bodies["sail0"]
    drag, lift = light_drag_lift(np.column_stack([c["x_m"], c["y_m"], c["z_m"]]),
                                 np.column_stack([c["n_s"], c["n_t"], c["n_h"]]),
                                 9.12e-4, 1.0, AU_M)
    assert np.allclose(drag, c["drag_m_s2"], rtol=1e-9, atol=1e-15)
    assert np.allclose(lift, c["lift_m_s2"], rtol=1e-9, atol=1e-15)
    assert np.any(np.abs(lift) > 3e-4)  # the sail did reach θ ≈ −35°, near maximum lift


@pytest.mark.system
def test_the_animation_has_one_frame_per_tick_up_to_the_budget(real_run, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    run, _ = real_run
    ticks = len(load_run(run).ticks_ns)
    assert ticks == RUN_S
    n, size = _count_frames(run / "report" / "animation.mp4")
    assert n == min(ticks, 600) and size == (WIDTH, HEIGHT)
    short = animate(run, tmp_path / "short.mp4", max_frames=16, fps=8)
    assert short.suffix == ".mp4"
    assert _count_frames(short)[0] == 16
    cap = cv2.VideoCapture(str(short))
    try:
        assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(8.0)
    finally:
        cap.release()


@pytest.mark.system
def test_the_page_renders_in_headless_chromium(real_run) -> None:  # type: ignore[no-untyped-def]
    if not os.path.exists(CHROMIUM):
        pytest.skip(f"{CHROMIUM} absent (apt-get install -y chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright absent (pip install playwright)")
    run, _ = real_run
    messages: list[str] = []
    shot = run / "screenshot.png"  # beside the page, not among its images
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                     args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1320, "height": 1000})
            page.on("console", lambda m: messages.append(f"{m.type}: {m.text}")
                    if m.type == "error" else None)
            page.on("pageerror", lambda e: messages.append(f"pageerror: {e}"))
            page.on("requestfailed", lambda r: messages.append(f"failed: {r.url}"))
            page.goto((run / "report.html").resolve().as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images).map(i => "
                                   "[i.dataset.file, i.complete, i.naturalWidth])")
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert messages == []
    assert images and all(ok and width > 0 for _, ok, width in images), images
    on_page = {f for f, _, _ in images}
    on_disk = {p.relative_to(run).as_posix() for p in (run / "report").glob("*.png")}
    assert on_page == on_disk - {"report/animation_poster.png"}  # the poster is the video's
    shot_img = cv2.imread(str(shot))
    assert shot_img is not None and shot_img.shape[0] > 3000  # the whole page, every plot


# -- the synthetic run ----------------------------------------------------------------------


def test_faults_detections_and_group_metrics_are_shown(synthetic: Path) -> None:
    page = build_report(synthetic, animation=False)
    files = _assert_pngs_decode_and_are_embedded(synthetic)
    assert "report/faults.png" in files and "report/group.png" in files
    assert "no faults" not in page.read_text()
    windows, marks = fault_timeline(load_run(synthetic))
    assert windows == [("a", 100.0, 150.0, "drop")]
    got = {(m.kind, m.row, round(m.t_s, 3)) for m in marks}
    assert got == {("fired", "a", 100.0), ("detected", "a", 120.5),
                   ("recovered", "a", 160.5), ("died", "a-fsw", 200.0)}
    est = fsw_estimates(load_run(synthetic))
    for sail in ("a", "b"):
        e = est[sail]
        assert len(e["t_ns"]) == 250
        assert np.allclose(e["theta_est_deg"] - e["theta_true_deg"], 0.01, atol=0.0026)


def test_a_long_run_is_sampled_to_the_frame_budget(synthetic: Path, tmp_path: Path) -> None:
    out = animate(synthetic, tmp_path / "anim.mp4", max_frames=100, fps=25)
    assert _count_frames(out)[0] == 100
    idx = frame_indices(250, 100)
    assert len(set(idx.tolist())) == 100 and idx[0] == 0 and idx[-1] == 249
    assert frame_indices(40, 600).tolist() == list(range(40))


def test_without_an_encoder_the_animation_is_a_gif(synthetic: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    class NoEncoder:
        def __init__(self, *_: object) -> None:
            pass

        def isOpened(self) -> bool:  # cv2's name
            return False

        def release(self) -> None:
            pass

    out = animate(synthetic, tmp_path / "anim.mp4", max_frames=12, writer=NoEncoder)
    assert out.suffix == ".gif" and not (tmp_path / "anim.mp4").exists()
    assert "animated GIF" in capsys.readouterr().err
    with Image.open(out) as im:
        assert getattr(im, "n_frames", 1) == 12


def test_an_out_ending_in_gif_gets_a_gif(synthetic: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from PIL import Image

    out = animate(synthetic, tmp_path / "anim.gif", max_frames=6)
    assert out == tmp_path / "anim.gif" and not (tmp_path / "anim.mp4").exists()
    assert out.read_bytes()[:4] == b"GIF8" and "animated GIF" in capsys.readouterr().err
    with Image.open(out) as im:
        assert getattr(im, "n_frames", 1) == 6
    assert (tmp_path / "anim_poster.png").exists()


def _corrupt(kind: str, run: Path) -> str:
    if kind == "summary-json":
        (run / "summary.json").write_text('{"outcome": "finished", ')
        return "summary.json: not valid JSON"
    if kind == "telemetry-number":
        lines = (run / "telemetry.csv").read_text().splitlines()
        lines[5] = lines[5].replace(",", ",abc", 3).replace(",abc", ",", 2)
        (run / "telemetry.csv").write_text("\n".join(lines) + "\n")
        return "telemetry.csv: line 6"
    if kind == "telemetry-header":
        (run / "telemetry.csv").write_text("time,who\n1,2\n")
        return "telemetry.csv: header lacks column(s) sim_time_ns"
    if kind == "candump":
        n = len((run / "can" / "a.log").read_text().splitlines()) + 1
        with (run / "can" / "a.log").open("a") as f:
            f.write("this is not a frame\n")
        return f"a.log: line {n}: not a candump log line: 'this is not a frame' ("  # said once
    if kind == "events":
        with (run / "events.jsonl").open("a") as f:
            f.write("{broken\n")
        return "events.jsonl: line 3 is not JSON"
    (run / "scenario.toml").write_text("[run\nname=")
    return "scenario.toml: not valid TOML"


@pytest.mark.parametrize("kind", ["summary-json", "telemetry-number",
                                  "telemetry-header", "candump", "events", "scenario"])
def test_a_corrupt_run_folder_exits_2_naming_the_file(synthetic: Path, tmp_path: Path,
                                                      kind: str,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    run = tmp_path / "run"
    shutil.copytree(synthetic, run, ignore=shutil.ignore_patterns("report*"))
    fragment = _corrupt(kind, run)
    with pytest.raises(ReportError, match=re.escape(fragment)):
        load_run(run)
    assert cli.main(["report", str(run), "--no-animation"]) == 2
    err = capsys.readouterr().err
    assert fragment in err and "Traceback" not in err
    assert not (run / "report.html").exists()


def test_a_run_whose_launcher_was_killed_is_reported_up_to_where_it_stopped(
        synthetic: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # SIGKILL leaves no summary.json and may cut each file in the middle of a line.
    run = tmp_path / "run"
    shutil.copytree(synthetic, run, ignore=shutil.ignore_patterns("report*"))
    (run / "summary.json").unlink()
    for name in ("telemetry.csv", "events.jsonl", "can/a.log"):
        text = (run / name).read_text()
        (run / name).write_text(text[: text.rstrip("\n").rfind("\n") + 8])  # 7 chars on
    rd = load_run(run)
    assert rd.summary["outcome"] == "unfinished"
    last_tick = max(int(ln.split(",")[0]) for ln in
                    (run / "telemetry.csv").read_text().splitlines()[1:-1])
    assert rd.summary["sim_seconds"] == last_tick / 1e9
    assert any("summary.json is missing" in n for n in rd.notes)
    assert sum("incomplete and was ignored" in n for n in rd.notes) == 3
    assert cli.main(["report", str(run), "--no-animation"]) == 0
    assert "unfinished" in (run / "report.html").read_text()
    assert "Traceback" not in capsys.readouterr().err
    # Without telemetry too there is nothing to report: still a clear refusal.
    (run / "telemetry.csv").unlink()
    with pytest.raises(ReportError, match=re.escape("summary.json: missing")):
        load_run(run)


def test_the_cli_end_to_end_reports_a_missing_folder_without_a_traceback(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, "-m", "hil", "report", str(tmp_path / "nowhere")],
                       capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2
    assert "no such run folder" in r.stderr and "Traceback" not in r.stderr


def test_a_file_given_for_the_run_folder_is_named_as_a_file(tmp_path: Path) -> None:
    f = tmp_path / "summary.json"
    f.write_text("{}")
    with pytest.raises(ReportError, match="a file, not a run folder"):
        load_run(f)
