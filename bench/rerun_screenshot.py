"""A screenshot of a training recording in Rerun's web viewer, as a user opening it in a browser sees it.

    python bench/rerun_screenshot.py --png /tmp/rerun.png                    # smoke-train, serve, shoot
    python bench/rerun_screenshot.py --rrd logs/run/recording.rrd --png /tmp/run.png
    python bench/rerun_screenshot.py --data /tmp/tiny --png /tmp/tiny.png --wait 40

Without ``--rrd`` it first runs the multi-task recipe's ``smoke`` preset (one thread, the
no-undo rule on, so that masked Q-values appear) into a temporary folder. The recording is
then served with ``rerun --serve-web`` and opened in headless Chromium, driven through the
DevTools protocol over a small standard-library WebSocket client (no browser automation
package needed); after ``--wait`` seconds of real time (the viewer's WebAssembly must load
and ingest the file, which a virtual-time budget does not wait for) the page is captured
as a PNG. Chromium is the Debian package ``chromium`` (``apt-get install -y chromium``).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.parse
import urllib.request
from contextlib import ExitStack, contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------------------- processes and ports
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with status {proc.returncode} before listening on port {port}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} did not listen on port {port} within {timeout:.0f} s")
        time.sleep(0.1)


@contextmanager
def running(cmd: list[str], log: Path, env: dict | None = None):
    """Run ``cmd`` in its own process group for the block; the whole group is stopped afterwards."""
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    try:
        yield proc
    finally:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=20)
        except ProcessLookupError:
            pass
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


# ---------------------------------------------------------------------------- a minimal WebSocket client
class DevTools:
    """One DevTools-protocol session over a WebSocket (RFC 6455: masked client frames, no extensions)."""

    def __init__(self, ws_url: str, timeout: float = 60.0) -> None:
        url = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((url.hostname, url.port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        request = (f"GET {url.path} HTTP/1.1\r\nHost: {url.hostname}:{url.port}\r\nUpgrade: websocket\r\n"
                   f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n")
        self.sock.sendall(request.encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("the browser closed the DevTools connection during the handshake")
            head += chunk
        status = head.split(b"\r\n", 1)[0].decode(errors="replace")
        if " 101 " not in status:
            raise ConnectionError(f"DevTools handshake refused: {status}")
        self.buffer = head.split(b"\r\n\r\n", 1)[1]
        self.next_id = 0

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("the browser closed the DevTools connection")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def _send_text(self, text: str) -> None:
        payload = text.encode()
        n = len(payload)
        header = bytes([0x81]) + (bytes([0x80 | n]) if n < 126 else bytes([0x80 | 126]) + struct.pack(">H", n)
                                  if n < 1 << 16 else bytes([0x80 | 127]) + struct.pack(">Q", n))
        mask = os.urandom(4)
        self.sock.sendall(header + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))

    def _receive_message(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)  # server frames are not masked
            opcode = b0 & 0x0F
            if opcode == 0x8:
                raise ConnectionError("the browser closed the DevTools connection")
            if opcode in (0x0, 0x1, 0x2):
                parts.append(payload)
                if b0 & 0x80:  # FIN
                    return b"".join(parts).decode()

    def call(self, method: str, **params) -> dict:
        """Send one command and return its result (events that arrive meanwhile are dropped)."""
        self.next_id += 1
        self._send_text(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self._receive_message())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"DevTools {method}: {message['error']}")
                return message.get("result", {})

    def close(self) -> None:
        self.sock.close()


# ---------------------------------------------------------------------------- the steps
def smoke_recording(folder: Path, data: str, extra: list[str]) -> Path:
    """Run the multi-task recipe's smoke preset into ``folder``; return its recording."""
    cmd = [sys.executable, str(ROOT / "recipes" / "multitask_ddqn.py"), "--preset", "smoke", "--data", data,
           "--out", str(folder), "--no-progress", "--threads", "1", "--overwrite", "--set", "env.no_undo=true", *extra]
    if data == "synth-921":
        cmd += ["--set", "cls_start_crops=16"]  # the smoke preset's default takes minutes on real-size images
    print("training:", " ".join(cmd[1:]), flush=True)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
    return folder / "recording.rrd"


def find_chromium(name: str | None) -> str:
    for candidate in ([name] if name else ["chromium", "chromium-browser", "google-chrome"]):
        path = shutil.which(candidate)
        if path:
            return path
    raise SystemExit("no Chromium found: apt-get install -y chromium (or pass --chromium)")


def screenshot(rrd: Path, png: Path, *, width: int, height: int, wait: float, chromium: str, work: Path) -> None:
    """Serve ``rrd`` to Rerun's web viewer, open it in headless Chromium, save a PNG after ``wait`` seconds."""
    rerun = shutil.which("rerun", path=os.path.dirname(sys.executable)) or shutil.which("rerun")
    if rerun is None:
        raise SystemExit("the rerun executable is not installed (pip install rerun-sdk)")
    grpc_port, web_port, devtools_port = free_port(), free_port(), free_port()
    viewer_url = (f"http://127.0.0.1:{web_port}/?renderer=webgl&url="
                  + urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe=""))
    browser = [chromium, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
               "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
               f"--user-data-dir={work / 'chromium-profile'}", f"--window-size={width},{height}",
               f"--remote-debugging-port={devtools_port}", "--remote-allow-origins=*", "about:blank"]
    with ExitStack() as stack:
        server = stack.enter_context(running(
            [rerun, "--serve-web", str(rrd), "--bind", "127.0.0.1", "--port", str(grpc_port), "--web-viewer-port", str(web_port)],
            work / "rerun.log", env=dict(os.environ, RERUN_APP_ONLY="true")))
        wait_for_port(grpc_port, server, "rerun --serve-web")
        wait_for_port(web_port, server, "rerun's web viewer")
        browser_proc = stack.enter_context(running(browser, work / "chromium.log"))
        wait_for_port(devtools_port, browser_proc, "chromium")
        with urllib.request.urlopen(f"http://127.0.0.1:{devtools_port}/json/list", timeout=30) as reply:
            page = next(t for t in json.load(reply) if t["type"] == "page")
        tools = DevTools(page["webSocketDebuggerUrl"])
        stack.callback(tools.close)
        tools.call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        tools.call("Page.navigate", url=viewer_url)
        print(f"viewer: {viewer_url}; waiting {wait:.0f} s", flush=True)
        time.sleep(wait)
        shot = tools.call("Page.captureScreenshot", format="png")
    png.parent.mkdir(parents=True, exist_ok=True)
    png.write_bytes(base64.b64decode(shot["data"]))
    print(f"wrote {png}")


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rrd", type=Path, help="an existing recording (default: smoke-train one)")
    p.add_argument("--png", type=Path, default=Path("/tmp/rerun_screenshot.png"), help="where the screenshot goes")
    p.add_argument("--data", default="synth-921", help="dataset of the smoke run: a built-in name or a dataset folder")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="extra config overrides of the smoke run")
    p.add_argument("--keep", type=Path, help="keep the smoke run's folder here (default: a temporary folder)")
    p.add_argument("--size", default="1600x1000", help="browser window, WIDTHxHEIGHT")
    p.add_argument("--wait", type=float, default=30.0, help="seconds of real time before the capture")
    p.add_argument("--chromium", help="the Chromium executable (default: found on PATH)")
    args = p.parse_args(argv)
    width, height = (int(v) for v in args.size.lower().split("x"))
    chromium = find_chromium(args.chromium)
    with tempfile.TemporaryDirectory(prefix="rerun-shot-") as tmp:
        work = Path(tmp)
        rrd = args.rrd
        if rrd is None:
            extra = [arg for item in args.set for arg in ("--set", item)]
            rrd = smoke_recording(args.keep or work / "run", args.data, extra)
        screenshot(rrd, args.png, width=width, height=height, wait=args.wait, chromium=chromium, work=work)
    return args.png


if __name__ == "__main__":
    main()
