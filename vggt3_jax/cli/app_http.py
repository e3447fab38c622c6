"""The HTTP side of `infer.py app` (vggt3_jax/cli/app.py): the page, its JSON API and the downloads.

GET / (and app.js, app.css: static/, shipped in the package), POST /api/session (a new tab's id and the
server's defaults), PUT /api/upload?session=S&name=N (one file, its length known before it is read),
POST /api/clear, POST /api/run (the options as JSON), GET /api/status, GET /api/download?what=zip|ply|
glb|colmap. Every failure is a JSON {"error": one line} that the page shows; the server goes on.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import traceback
import urllib.parse
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from vggt3_jax.data.images import InputError

STATIC = os.path.join(os.path.dirname(os.path.abspath(__file__)), "static")
PAGES = {"/": ("app.html", "text/html"), "/app.js": ("app.js", "text/javascript"),
         "/app.css": ("app.css", "text/css")}
DOWNLOADS = {"ply": ("points.ply", "application/octet-stream"), "glb": ("scene.glb", "model/gltf-binary"),
             "zip": ("", "application/zip"), "colmap": ("sparse", "application/zip")}

def zip_of(folder: str):
    """A temporary file holding a zip of `folder` (its name inside is the folder's)."""
    out = tempfile.TemporaryFile()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        for root, _, files in os.walk(folder):
            for f in sorted(files):
                full = os.path.join(root, f)
                z.write(full, os.path.relpath(full, os.path.dirname(folder)))
    out.seek(0)
    return out


class Handler(BaseHTTPRequestHandler):
    """The page, its API (JSON) and the downloads; every failure is a JSON {"error": line} the page shows."""

    app = None  # the App (vggt3_jax/cli/app.py), set on the subclass app.start makes
    server_version = "vggt3-app"

    def log_message(self, fmt, *args):  # quiet: the page says what happens
        pass

    def _send(self, code: int, body: bytes, ctype: str, extra: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(body)

    def _json(self, obj, code: int = 200) -> None:
        self._send(code, json.dumps(obj).encode(), "application/json")

    def _query(self) -> tuple[str, dict]:
        url = urllib.parse.urlsplit(self.path)
        return url.path, {k: v[-1] for k, v in urllib.parse.parse_qs(url.query).items()}

    def _guarded(self, fn) -> None:
        try:
            try:
                if not host_allowed(self.app.host, self.headers.get("Host", "")):
                    raise PermissionError("this server answers only to its own address (localhost)")
                fn()
            except (BrokenPipeError, ConnectionResetError):
                raise
            except Exception as e:  # every failure is a line in the page; the server goes on
                self.close_connection = True  # a body left unread must not be taken for the next request
                code = 403 if isinstance(e, PermissionError) else 404 if isinstance(e, KeyError) else \
                    400 if isinstance(e, (InputError, ValueError)) else 500
                text = str(e.args[0]) if isinstance(e, KeyError) else str(e)
                if code == 500:  # a bug: its traceback on the server's console
                    traceback.print_exc()
                self._json({"error": text if code < 500 else f"internal error: {type(e).__name__}: {e}"}, code)
        except (BrokenPipeError, ConnectionResetError):  # the browser went away
            pass

    def do_GET(self):
        self._guarded(self._get)

    def do_POST(self):
        self._guarded(self._post)

    def do_PUT(self):
        self._guarded(self._put)

    def _get(self) -> None:
        path, q = self._query()
        if path in PAGES:
            name, ctype = PAGES[path]
            with open(os.path.join(STATIC, name), "rb") as f:
                return self._send(200, f.read(), ctype + "; charset=utf-8")
        if path == "/api/status":
            return self._json(self.app.session(q.get("session")).status())
        if path == "/api/download":
            return self._download(self.app.session(q.get("session")), q.get("what", ""))
        raise KeyError(f"{path}: no such page")

    def _post(self) -> None:
        path, q = self._query()
        if path == "/api/session":
            return self._json({"session": self.app.new_session(), "defaults": self.app.defaults,
                               "max_upload": self.app.max_upload})
        s = self.app.session(q.get("session"))
        if path == "/api/run":
            n = int(self.headers.get("Content-Length") or 0)
            if n > 1 << 16:
                raise InputError("the run's options are too long")
            body = json.loads(self.rfile.read(n) or b"{}")
            if not isinstance(body, dict):
                raise InputError("the run's options: expected a JSON object")
            self.app.start(q["session"], s, body)
            return self._json(s.status())
        if path == "/api/clear":
            if s.state in ("queued", "running"):
                raise InputError("a run is in progress in this tab: wait for it to finish")
            for p in s.uploads.values():
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(p)
            s.uploads.clear()
            return self._json(s.status())
        raise KeyError(f"{path}: no such call")

    def _put(self) -> None:
        path, q = self._query()
        if path != "/api/upload":
            raise KeyError(f"{path}: no such call")
        s = self.app.session(q.get("session"))
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            raise InputError("an upload needs its length (Content-Length)")
        if s.state in ("queued", "running"):
            raise InputError("a run is in progress in this tab: wait for it to finish before adding files")
        self.app.upload(s, q.get("name", ""), int(length), self.rfile)
        self._json(s.status())

    def _download(self, s, what: str) -> None:
        if what not in DOWNLOADS:
            raise InputError(f"{what!r}: expected one of {', '.join(DOWNLOADS)}")
        if s.result is None:
            raise InputError("nothing to download yet: run a reconstruction first")
        result = os.path.join(s.folder, "result")
        name, ctype = DOWNLOADS[what]
        target = os.path.join(result, name) if name else result
        f = zip_of(target) if ctype == "application/zip" else open(target, "rb")
        with f:
            size = f.seek(0, 2)
            f.seek(0)
            filename = {"zip": "reconstruction.zip", "colmap": "colmap.zip"}.get(what, name)
            self.send_response(200)
            for k, v in (("Content-Type", ctype), ("Content-Length", str(size)),
                         ("Content-Disposition", f'attachment; filename="{filename}"')):
                self.send_header(k, v)
            self.end_headers()
            shutil.copyfileobj(f, self.wfile)


LOOPBACK = ("127.0.0.1", "localhost", "::1")


def host_allowed(bound: str, header: str) -> bool:
    """Bound to this machine only, a request must name this machine: a web page elsewhere whose name
    resolves to 127.0.0.1 (DNS rebinding) then cannot drive the app from the user's browser."""
    if bound not in LOOPBACK:
        return True
    name = header.rsplit(":", 1)[0] if not header.endswith("]") else header
    return name.strip("[]").lower() in LOOPBACK


def bind(host: str, port: int) -> ThreadingHTTPServer:
    """The HTTP server on `port`, or the next free one of the ten that follow (port 0: any free one)."""
    for p in [port] if port == 0 else range(port, min(port + 10, 65536)):
        try:
            return ThreadingHTTPServer((host, p), Handler)
        except OSError as e:
            err = e
    raise InputError(f"--port {port}: could not listen on {host}:{port}-{port + 9} ({err.strerror})")
