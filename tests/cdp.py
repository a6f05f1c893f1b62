"""Headless Chromium driven through the Chrome DevTools Protocol, with the standard library only.

    with Chromium(tmp_path / "profile") as browser:
        page = browser.open("file:///.../index.html")   # PageLoad: errors, images, links, data-key texts
        browser.screenshot(tmp_path / "index.png")

The browser is Debian's `chromium` (/usr/bin/chromium), started with a fresh profile and
--remote-debugging-port=0; the port is read from the profile's DevToolsActivePort file and the
page's WebSocket is spoken here (RFC 6455: masked client frames, no extensions). Only loopback
is contacted.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
)

# What a page reports about itself once loaded (evaluated in the page).
PAGE_PROBE = """JSON.stringify({
  title: document.title,
  images: [...document.images].map(i => ({src: i.src, ok: i.complete && i.naturalWidth > 0, width: i.naturalWidth})),
  links: [...document.querySelectorAll('a[href]')].map(a => a.href),
  sheets: [...document.querySelectorAll('link[rel=stylesheet]')].map(l => ({href: l.href, loaded: l.sheet !== null})),
  body_background: getComputedStyle(document.body).backgroundColor,
  keys: [...document.querySelectorAll('[data-key]')].map(e => [e.getAttribute('data-key'), e.textContent.trim()]),
  ids: [...document.querySelectorAll('[id]')].map(e => e.id),
  svgs: [...document.querySelectorAll('svg')].map(s => ({label: s.getAttribute('aria-label') || '',
         polylines: s.querySelectorAll('polyline').length, rects: s.querySelectorAll('rect').length,
         switches: s.querySelectorAll('circle.switch').length})),
  scripts: document.scripts.length,
  text: document.body.innerText,
})"""


def available() -> bool:
    return Path(CHROMIUM).is_file() and os.access(CHROMIUM, os.X_OK)


@dataclass
class PageLoad:
    url: str
    errors: list = field(default_factory=list)  # console errors, exceptions, failed loads
    info: dict = field(default_factory=dict)  # PAGE_PROBE's answer


class _WebSocket:
    def __init__(self, host: str, port: int, path: str, timeout: float = 30.0):
        self.sock = socket.create_connection((host, port), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET {path} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the connection during the handshake")
            head += chunk
        status = head.split(b"\r\n", 1)[0]
        if b" 101 " not in status + b" ":
            raise ConnectionError(f"DevTools refused the WebSocket: {status!r}")
        self.buffer = head.split(b"\r\n\r\n", 1)[1]

    def _read(self, n: int) -> bytes:
        while len(self.buffer) < n:
            chunk = self.sock.recv(max(65536, n - len(self.buffer)))
            if not chunk:
                raise ConnectionError("DevTools closed the connection")
            self.buffer += chunk
        out, self.buffer = self.buffer[:n], self.buffer[n:]
        return out

    def send(self, text: str) -> None:
        data = text.encode()
        head = bytearray([0x81])
        if len(data) < 126:
            head.append(0x80 | len(data))
        elif len(data) < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", len(data))
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", len(data))
        mask = os.urandom(4)
        self.sock.sendall(bytes(head) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._read(2)
            opcode, n = b0 & 0x0F, b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            mask = self._read(4) if b1 & 0x80 else None
            payload = self._read(n)
            if mask:
                payload = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
            if opcode == 0x8:
                raise ConnectionError("DevTools closed the WebSocket")
            if opcode in (0x9, 0xA):  # ping / pong: not used by DevTools
                continue
            parts.append(payload)
            if b0 & 0x80:
                return b"".join(parts).decode()

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class Chromium:
    """One headless Chromium with one page; a context manager."""

    def __init__(self, profile_dir, width: int = 1280, height: int = 900):
        self.profile = Path(profile_dir)
        shutil.rmtree(self.profile, ignore_errors=True)
        self.profile.mkdir(parents=True)
        self.size = (width, height)
        self.proc = subprocess.Popen(
            [CHROMIUM, *FLAGS, f"--user-data-dir={self.profile}", "--remote-debugging-port=0", "about:blank"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        self.ws = None
        self.next_id = 0
        self.events: list[dict] = []

    def __enter__(self) -> Chromium:
        port_file = self.profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not (port_file.is_file() and len(port_file.read_text().splitlines()) >= 2):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise RuntimeError(f"{CHROMIUM} did not open its DevTools port (exit {self.proc.poll()})")
            time.sleep(0.1)
        port = int(port_file.read_text().splitlines()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=30) as r:
            targets = json.loads(r.read())
        page = next(t for t in targets if t.get("type") == "page")
        path = "/" + page["webSocketDebuggerUrl"].split("/", 3)[3]
        self.ws = _WebSocket("127.0.0.1", port, path)
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable")
        w, h = self.size
        self.call("Emulation.setDeviceMetricsOverride", width=w, height=h, deviceScaleFactor=1, mobile=False)
        return self

    def __exit__(self, *exc) -> None:
        if self.ws is not None:
            self.ws.close()
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def call(self, method: str, timeout: float = 60.0, **params) -> dict:
        """Send one command and wait for its answer (events that come first are kept in self.events)."""
        assert self.ws is not None
        self.next_id += 1
        my = self.next_id
        self.ws.send(json.dumps({"id": my, "method": method, "params": params}))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == my:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            if "method" in msg:
                self.events.append(msg)
        raise TimeoutError(f"{method}: no answer in {timeout} s")

    def _wait_event(self, name: str, timeout: float) -> None:
        assert self.ws is not None
        deadline = time.monotonic() + timeout
        while not any(e["method"] == name for e in self.events):
            if time.monotonic() > deadline:
                raise TimeoutError(f"no {name} in {timeout} s")
            self.events.append(json.loads(self.ws.recv()))

    def open(self, url: str, timeout: float = 60.0) -> PageLoad:
        """Navigate, wait for the load event, and report the page's errors and contents."""
        self.events = []
        result = self.call("Page.navigate", url=url)
        if result.get("errorText"):
            return PageLoad(url, errors=[f"navigation: {result['errorText']}"])
        self._wait_event("Page.loadEventFired", timeout)
        probe = self.call("Runtime.evaluate", expression=PAGE_PROBE, returnByValue=True)
        info = json.loads(probe["result"]["value"])
        return PageLoad(url, errors=self.errors(), info=info)

    def errors(self) -> list[str]:
        """The console errors, uncaught exceptions and failed loads seen since the last navigation."""
        out = []
        for e in self.events:
            m, p = e["method"], e.get("params", {})
            if m == "Runtime.exceptionThrown":
                out.append(f"exception: {p['exceptionDetails'].get('text')}")
            elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append(f"console.{p['type']}: {[a.get('value') for a in p.get('args', [])]}")
            elif m == "Log.entryAdded" and p["entry"].get("level") == "error":
                out.append(f"log: {p['entry'].get('text')} ({p['entry'].get('url', '')})")
            elif m == "Network.loadingFailed":
                out.append(f"load failed: {p.get('errorText')} ({p.get('requestId')})")
        return out

    def screenshot(self, path, max_height: int = 8000) -> Path:
        """A PNG of the whole page (up to max_height CSS pixels)."""
        metrics = self.call("Page.getLayoutMetrics")
        size = metrics.get("cssContentSize") or metrics["contentSize"]
        clip = {"x": 0, "y": 0, "width": self.size[0], "height": min(max_height, size["height"]), "scale": 1}
        shot = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True, clip=clip)
        path = Path(path)
        path.write_bytes(base64.b64decode(shot["data"]))
        return path
