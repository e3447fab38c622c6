"""`infer.py app`: a local web page to reconstruct from the browser (docs/app.md).

The page (static/app.html, app.js) uploads photos or a video one file at a time, starts a run with the
options infer.py takes, polls its progress and shows the result in the viewer's own 3D view (one viser
server per finished run, vggt3_jax.cli.viewer, in a frame of the page) with download links.

Safe by default: it listens on 127.0.0.1 only (another --host is said to be reachable by anyone on the
network); every upload is size-limited before it is read (--max-upload-mb, per tab) and checked as the
command line checks its inputs (the image loader's own validation: a text file named .jpg is refused
with that loader's line, shown in the page); each browser tab has its own session id, uploads and
output folder (OUTPUT/SESSION/result). Runs happen in one worker process (app_worker.py) that keeps
one model per checkpoint; stopping the server (Ctrl-C, SIGTERM) kills it and removes what it had not
finished, so OUTPUT holds finished reconstructions only.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import queue
import re
import secrets
import shutil
import sys
import threading
import time

from vggt3_jax.cli import viewer
from vggt3_jax.cli.app_http import LOOPBACK, Handler, bind
from vggt3_jax.cli.app_worker import worker_main
from vggt3_jax.config.options import TTT_STEP_CHOICES
from vggt3_jax.data.images import IMAGE_EXTS, VIDEO_EXTS, InputError, decode_image, video_frames
from vggt3_jax.io.atomic import INTERRUPTED, atomic_file

CHUNK = 1 << 20


def add_parser(sub) -> None:
    from vggt3_jax.cli.console import add_console_args

    a = sub.add_parser("app", help="a local web page: upload photos or a video, reconstruct, view, download")
    a.add_argument("--port", type=int, default=8090, help="port (the next free one if taken; the address is printed)")
    a.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: this machine only; "
                                                       "0.0.0.0 lets anyone on the network use it)")
    a.add_argument("--output", default="app_output", help="folder of the runs, one subfolder per browser tab")
    a.add_argument("--checkpoint", default="demo", help="the checkpoint the page offers first (as infer.py "
                                                        "--checkpoint; the page can name another)")
    a.add_argument("--size", type=int, default=None, help="model-input width/long side (default: the model's own)")
    a.add_argument("--fps", type=float, default=1.0, help="frames per second sampled from videos")
    a.add_argument("--max-upload-mb", type=float, default=1024.0,
                   help="most megabytes one tab may upload in all (default 1024)")
    add_console_args(a)


@dataclasses.dataclass
class Session:
    """One browser tab: its uploads, its run and the viewer of its last result."""

    folder: str
    uploads: dict = dataclasses.field(default_factory=dict)  # file name -> path
    state: str = "idle"  # idle, queued, running, done, error
    phase: str = ""
    started: float = 0.0
    error: str | None = None
    result: dict | None = None
    viewer: object = None  # the viser server showing the result
    viewer_port: int | None = None

    def status(self) -> dict:
        elapsed = round(time.time() - self.started, 1) if self.started else 0.0
        return dict(state=self.state, phase=self.phase, elapsed=elapsed, error=self.error, result=self.result,
                    uploads=sorted(self.uploads), viewer_port=self.viewer_port)


def safe_name(name: str) -> str:
    """The upload's own file name, reduced to characters that are safe in a path, extension kept."""
    base = re.sub(r"[^A-Za-z0-9._-]", "_", os.path.basename(name.replace("\\", "/"))).lstrip(".")
    if not base.lower().endswith(IMAGE_EXTS + VIDEO_EXTS):
        raise InputError(f"{name or '(no name)'}: not an image or video file; expected one of "
                         f"{', '.join(IMAGE_EXTS + VIDEO_EXTS)}")
    return base


def check_upload(path: str, shown: str) -> None:
    """The command line's checks on an input file, its messages naming the uploaded file."""
    try:
        if path.lower().endswith(VIDEO_EXTS):
            next(iter(video_frames(path, 1.0)))
        else:
            decode_image(path)
    except InputError as e:
        raise InputError(str(e).replace(path, shown)) from None


def run_options(body: dict, defaults: dict) -> dict:
    """The page's options, checked as infer.py checks its flags (a bad one: an InputError naming it)."""
    mode = body.get("mode", "crop")
    if mode not in ("crop", "pad", "square"):
        raise InputError(f"mode {mode!r}: expected crop, pad or square")
    conf = _number(body.get("conf_percentile", 50), "confidence percentile")
    if not 0 <= conf <= 100:
        raise InputError(f"confidence percentile {conf:g}: expected a percentile in [0, 100]")
    steps = str(body.get("ttt_steps", "2"))
    if steps not in TTT_STEP_CHOICES:
        raise InputError(f"inner steps {steps!r}: expected one of {', '.join(TTT_STEP_CHOICES)}")
    focal = body.get("focal_px")
    focal = None if focal in (None, "") else _number(focal, "focal length")
    if focal is not None and not focal > 0:
        raise InputError(f"focal length {focal:g}: expected a positive focal length in original pixels")
    checkpoint = str(body.get("checkpoint") or defaults["checkpoint"]).strip()
    return dict(defaults, checkpoint=checkpoint, mode=mode, conf_percentile=conf, ttt_steps=steps,
                ba=bool(body.get("ba")), focal_px=focal)


def _number(value, what: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{what} {value!r}: expected a number") from None
    if out != out or out in (float("inf"), float("-inf")):
        raise InputError(f"{what} {value!r}: expected a finite number")
    return out


class App:
    """The sessions, the worker process and the thread that follows its events."""

    def __init__(self, output: str, host: str, defaults: dict, max_upload: int):
        self.output, self.host, self.defaults, self.max_upload = os.path.abspath(output), host, defaults, max_upload
        self.sessions: dict[str, Session] = {}
        self.lock, self.closing = threading.Lock(), False
        self.ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: no forked JAX threads
        self._start_worker()
        threading.Thread(target=self._watch, daemon=True).start()

    def _start_worker(self) -> None:
        """A worker with queues (and a thread following its events) of its own: one killed mid-write
        leaves a half message in its events pipe, on which a read would wait for ever."""
        self.jobs, self.events = self.ctx.Queue(), self.ctx.Queue()
        self.worker = self.ctx.Process(target=worker_main, args=(self.jobs, self.events), daemon=True)
        self.worker.start()
        threading.Thread(target=self._follow, args=(self.worker, self.events), daemon=True).start()

    def new_session(self) -> str:
        sid = secrets.token_hex(8)
        with self.lock:
            self.sessions[sid] = Session(os.path.join(self.output, sid))
        return sid

    def session(self, sid: str | None) -> Session:
        s = self.sessions.get(sid or "")
        if s is None:
            raise KeyError("no such session (the server restarted?): reload the page")
        return s

    def upload(self, s: Session, name: str, length: int, body) -> str:
        """Stream `length` bytes into the session's uploads (atomically), then check them as inputs."""
        name = safe_name(name)
        used = sum(os.path.getsize(p) for n, p in s.uploads.items() if n != name)
        if used + length > self.max_upload:
            raise InputError(f"{name}: {length / 1e6:.1f} MB would bring this tab's uploads to "
                             f"{(used + length) / 1e6:.1f} MB; the server takes at most "
                             f"{self.max_upload / 1e6:g} MB (--max-upload-mb)")
        path = os.path.join(s.folder, "uploads", name)
        # checked under a hidden name of its own: a bad file never replaces a good one of the same name
        staged = os.path.join(s.folder, "uploads", f".checking-{secrets.token_hex(4)}-{name}")
        with atomic_file(staged, "wb") as f:
            left = length
            while left > 0:
                data = body.read(min(CHUNK, left))
                if not data:
                    raise InputError(f"{name}: the upload ended after {length - left} of {length} bytes")
                f.write(data)
                left -= len(data)
        try:
            check_upload(staged, name)
            os.replace(staged, path)
        finally:
            if os.path.exists(staged):
                os.unlink(staged)
        s.uploads[name] = path
        return name

    def start(self, sid: str, s: Session, body: dict) -> None:
        opts = run_options(body, self.defaults)
        if s.state in ("queued", "running"):
            raise InputError("a run is already in progress in this tab: wait for it to finish")
        if not s.uploads:
            raise InputError("no photos or video uploaded yet: drop some on the page first")
        s.state, s.phase, s.error, s.started = "queued", "waiting for the worker", None, time.time()
        self.jobs.put(dict(opts, session=sid, files=[s.uploads[n] for n in sorted(s.uploads)],
                           output=os.path.join(s.folder, "result")))

    def _watch(self) -> None:
        """A worker that died is replaced (checked apart from the event reader, which a half-written
        message of the dead worker can block)."""
        while not self.closing:
            time.sleep(0.5)
            if not self.worker.is_alive() and not self.closing:
                self._lost_worker()

    def _follow(self, worker, events) -> None:
        while not self.closing and worker is self.worker:
            try:
                sid, kind, payload = events.get(timeout=1.0)
            except queue.Empty:
                continue
            except (EOFError, OSError, ValueError):  # the queue is closed (the server is stopping)
                return
            s = self.sessions.get(sid)
            if s is None or worker is not self.worker:  # (a replaced worker's last events are stale)
                continue
            if kind == "phase":
                s.state, s.phase = "running", payload
            elif kind == "error":
                s.state, s.error, s.phase = "error", payload, ""
            else:
                self._show(s, payload)

    def _lost_worker(self) -> None:
        """The worker died (killed, out of memory, a crash in native code): its runs fail in their pages
        and a new worker takes the next ones."""
        code = self.worker.exitcode
        for s in list(self.sessions.values()):
            if s.state in ("queued", "running"):
                s.state, s.phase = "error", ""
                s.error = (f"the worker process ended during the run (exit code {code}); a new one was started: "
                           "press Reconstruct to run again")
        self._start_worker()

    def _show(self, s: Session, result: dict) -> None:
        """A finished run: its result in a new viewer (the previous one of this tab stops)."""
        if s.viewer is not None:
            s.viewer.stop()
        try:
            s.viewer, _ = viewer.serve(os.path.join(s.folder, "result"), port=0, host=self.host, block=False,
                                       percentile=result.get("conf_percentile", 50.0))
            s.viewer_port = s.viewer.get_port()
        except Exception as e:  # the folder is there and complete; only the 3D view failed
            s.viewer, s.viewer_port, result = None, None, dict(result, warning=f"the 3D view failed: {e}")
        s.state, s.phase, s.result = "done", "", result

    def close(self) -> None:
        """End the worker (a run in progress ends with it), then remove what it left unfinished."""
        self.closing = True
        if self.worker.is_alive():
            self.worker.kill()
        self.worker.join()
        for q in (self.jobs, self.events):  # their locks and feeder threads go now, not at exit
            q.close()
            q.join_thread()
        for s in list(self.sessions.values()):
            if s.viewer is not None:
                s.viewer.stop()
            sweep(s.folder)


def sweep(folder: str) -> None:
    """Remove the atomic writers' temporaries (hidden entries) under a session folder: only this app writes
    there, and a finished folder or file has its final, visible name."""
    for sub in (folder, os.path.join(folder, "uploads")):
        if os.path.isdir(sub):
            for entry in os.listdir(sub):
                if entry.startswith("."):
                    p = os.path.join(sub, entry)
                    shutil.rmtree(p) if os.path.isdir(p) and not os.path.islink(p) else os.unlink(p)



def start(output: str, host: str = "127.0.0.1", port: int = 8090, defaults: dict | None = None,
          max_upload_mb: float = 1024.0):
    """The app, serving in a thread: -> (its App, the HTTP server). app.close() + httpd.shutdown() end it."""
    if host not in LOOPBACK:
        print(f"warning: --host {host}: anyone who can reach this machine on the network can use the app "
              "(upload files, run the model, read every tab's results); use it on a trusted network only",
              file=sys.stderr, flush=True)
    defaults = dict(dict(checkpoint="demo", size=None, fps=1.0, no_cache=False), **(defaults or {}))
    app = App(output, host, defaults, int(max_upload_mb * 1e6))
    httpd = bind(host, port)
    httpd.RequestHandlerClass = type("AppHandler", (Handler,), {"app": app})
    httpd.daemon_threads = True
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    print(f"app at {' or '.join(viewer.addresses(host, httpd.server_address[1]))}; runs go to {app.output}; "
          "Ctrl-C stops it", flush=True)
    return app, httpd


def cmd_app(args) -> int:
    from vggt3_jax.cli.common import UsageError

    if not 0 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: expected a port number in 0-65535")
    if not args.max_upload_mb > 0:
        raise UsageError(f"--max-upload-mb {args.max_upload_mb:g}: expected a positive number of megabytes")
    if args.size is not None and (args.size < 14 or args.size % 14):
        raise UsageError(f"--size {args.size}: expected a positive multiple of 14 (the patch size), e.g. 518")
    defaults = dict(checkpoint=args.checkpoint, size=args.size, fps=args.fps, no_cache=args.no_cache)
    app, httpd = start(args.output, args.host, args.port, defaults, args.max_upload_mb)
    try:
        while True:
            time.sleep(0.5)
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM (run_command's handler raises it for both)
        pass
    finally:
        httpd.shutdown()
        app.close()
    INTERRUPTED.clear()  # stopping is how the app ends: its output is complete, the exit is a normal one
    print(f"stopped: finished runs are in {app.output}; a run in progress was discarded", flush=True)
    return 0
