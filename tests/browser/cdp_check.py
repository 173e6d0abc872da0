"""Drives headless Chromium through the DevTools protocol for dashboard.sh.

Standard library only (the machines have no internet, so no pip): a minimal
WebSocket client, then CDP calls to send the token, load the page, read its
DOM, click Cancel, and save a screenshot and the DOM. Settings come from the
environment that dashboard.sh sets. Prints one "ok: ..." line per check and
exits 1 with "FAIL: ..." on the first check that does not hold.
"""

import base64
import json
import os
import socket
import struct
import sys
import time
import urllib.request

URL = os.environ["PARAVOL_URL"]
TOKEN = os.environ.get("PARAVOL_TOKEN", "")
OUT = os.environ["PARAVOL_OUT"]
PROFILE = os.environ["PARAVOL_PROFILE"]
CANCEL = os.environ.get("PARAVOL_CANCEL", "1") == "1"
LOGIN = os.environ.get("PARAVOL_LOGIN", "0") == "1"
TIMEOUT_S = float(os.environ.get("PARAVOL_TIMEOUT_S", "30"))


def fail(why):
    print("FAIL: " + why)
    sys.exit(1)


class WebSocket:
    """Just enough of RFC 6455 for CDP: masked text frames out, frames in."""

    def __init__(self, url):
        assert url.startswith("ws://"), url
        host_port, path = url[len("ws://"):].split("/", 1)
        host, port = host_port.rsplit(":", 1)
        self.sock = socket.create_connection((host, int(port)), timeout=TIMEOUT_S)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall(
            (
                f"GET /{path} HTTP/1.1\r\nHost: {host_port}\r\n"
                "Upgrade: websocket\r\nConnection: Upgrade\r\n"
                f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
            ).encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            byte = self.sock.recv(1)
            if not byte:
                fail("chromium closed the DevTools connection during the handshake")
            head += byte
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            fail("DevTools refused the WebSocket: " + head.split(b"\r\n", 1)[0].decode())

    def send(self, text):
        data = text.encode()
        header = bytearray([0x81])
        n = len(data)
        if n < 126:
            header.append(0x80 | n)
        elif n < 65536:
            header.append(0x80 | 126)
            header += struct.pack(">H", n)
        else:
            header.append(0x80 | 127)
            header += struct.pack(">Q", n)
        mask = os.urandom(4)
        header += mask
        self.sock.sendall(bytes(header) + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def _exact(self, n):
        buf = bytearray()
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                fail("chromium closed the DevTools connection")
            buf += chunk
        return bytes(buf)

    def recv(self):
        message = b""
        while True:
            b1, b2 = self._exact(2)
            n = b2 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._exact(8))[0]
            payload = self._exact(n)
            opcode = b1 & 0x0F
            if opcode == 8:
                fail("chromium closed the DevTools connection")
            if opcode in (9, 10):  # ping, pong: not used by CDP
                continue
            message += payload
            if b1 & 0x80:
                return message.decode()


class Page:
    def __init__(self, ws):
        self.ws = ws
        self.next_id = 0

    def call(self, method, **params):
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self.ws.recv())
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    fail(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def eval(self, expression):
        result = self.call(
            "Runtime.evaluate", expression=expression, returnByValue=True, awaitPromise=True
        )
        if "exceptionDetails" in result:
            fail(f"page script failed: {result['exceptionDetails'].get('text')}: {expression}")
        return result["result"].get("value")


def devtools_page():
    """The WebSocket URL of chromium's first page, once it has started."""
    port_file = os.path.join(PROFILE, "DevToolsActivePort")
    deadline = time.time() + TIMEOUT_S
    while not os.path.exists(port_file):
        if time.time() > deadline:
            fail("chromium did not start (no DevToolsActivePort)")
        time.sleep(0.1)
    time.sleep(0.1)
    with open(port_file) as f:
        port = f.readline().strip()
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=TIMEOUT_S) as r:
        targets = json.load(r)
    pages = [t for t in targets if t.get("type") == "page"]
    if not pages:
        fail("chromium has no page")
    return pages[0]["webSocketDebuggerUrl"]


# Reads what a user sees: job rows, progress, traffic cells, live status.
READ_STATE = """(() => {
  const jobs = [...document.querySelectorAll('#jobs tbody tr[id^="job-"]')].map(tr => {
    const p = tr.querySelector('.progress');
    return { id: tr.id.slice(4), state: tr.dataset.state,
             done: p ? Number(p.dataset.done) : -1, total: p ? Number(p.dataset.total) : -1,
             cancel: !!document.getElementById('cancel-' + tr.id.slice(4)) };
  });
  const rates = [...document.querySelectorAll('#traffic td[data-from][data-to]')]
    .map(td => Number(td.dataset.bytesPerS));
  const status = document.getElementById('status');
  return { jobs, cells: rates.length, max_rate: Math.max(0, ...rates),
           status: status ? status.textContent : '' };
})()"""


def wait_for(page, what, predicate):
    deadline = time.time() + TIMEOUT_S
    state = None
    while time.time() < deadline:
        state = page.eval(READ_STATE)
        found = predicate(state)
        if found:
            return state, found
        time.sleep(0.25)
    fail(f"{what} (within {TIMEOUT_S:.0f} s; last seen: {json.dumps(state)})")


def loaded(page):
    deadline = time.time() + TIMEOUT_S
    while page.eval("document.readyState") != "complete":
        if time.time() > deadline:
            fail("the page did not finish loading")
        time.sleep(0.1)


def save(name, data):
    path = os.path.join(OUT, name)
    with open(path, "wb") as f:
        f.write(data)
    return path


def main():
    page = Page(WebSocket(devtools_page()))
    page.call("Network.enable")
    if TOKEN and not LOGIN:
        page.call("Network.setExtraHTTPHeaders", headers={"Authorization": "Bearer " + TOKEN})
    page.call("Page.enable")
    page.call("Page.navigate", url=URL)
    loaded(page)
    if LOGIN:
        # Sign in through the form, as a person would; the cookie it sets
        # must then carry the page, its event stream and its actions.
        if not page.eval("!!document.getElementById('login-form')"):
            fail("LOGIN=1 but the dashboard showed no login form")
        page.eval("document.querySelector('#login-form input[name=token]').value = "
                  + json.dumps(TOKEN) + ", document.getElementById('login-form').submit(), true")
        time.sleep(0.5)
        loaded(page)
        print("ok: signed in through the login form")
    if page.eval("!!document.getElementById('login-form')"):
        fail("the dashboard asked for a token (pass TOKEN or PARAVOL_TOKEN)")

    state, _ = wait_for(page, "no job row is shown", lambda s: s["jobs"])
    print(f"ok: {len(state['jobs'])} job row(s): " + ", ".join(
        f"#job-{j['id']} {j['state']} {j['done']}/{j['total']}" for j in state["jobs"]))
    wait_for(page, "the event stream did not connect", lambda s: s["status"] == "live")
    print("ok: the page is live (server-sent events)")

    running = lambda s: next((j for j in s["jobs"] if j["state"] == "running"), None)
    state, job = wait_for(page, "no job is running", running)
    first_done = job["done"]
    state, later = wait_for(
        page,
        f"the progress of job {job['id']} did not advance past {first_done}",
        lambda s: next((j for j in s["jobs"] if j["id"] == job["id"]
                        and j["done"] > first_done), None),
    )
    print(f"ok: job {job['id']} progress advanced {first_done} -> {later['done']} "
          f"of {later['total']}")

    state, _ = wait_for(page, "the traffic matrix stayed zero", lambda s: s["max_rate"] > 0)
    print(f"ok: traffic matrix has {state['cells']} cells, busiest "
          f"{state['max_rate']:.0f} bytes/s")

    # Let the frame strip load before the picture is taken.
    time.sleep(1.0)
    shot = page.call("Page.captureScreenshot", format="png", captureBeyondViewport=True)
    print("ok: screenshot " + save("dashboard.png", base64.b64decode(shot["data"])))

    if CANCEL:
        job_id = later["id"]
        if not page.eval(f"!!document.getElementById('cancel-{job_id}')"):
            fail(f"job {job_id} is running but has no #cancel-{job_id} button")
        page.eval(f"document.getElementById('cancel-{job_id}').click(), true")
        state, cancelled = wait_for(
            page,
            f"job {job_id} did not become cancelled after the click",
            lambda s: next((j for j in s["jobs"] if j["id"] == job_id
                            and j["state"] == "cancelled"), None),
        )
        time.sleep(2.0)
        after = next(j for j in page.eval(READ_STATE)["jobs"] if j["id"] == job_id)
        if after["done"] != cancelled["done"] or after["state"] != "cancelled":
            fail(f"job {job_id} went on after the cancel: {cancelled} then {after}")
        print(f"ok: cancel from the page stopped job {job_id} at "
              f"{after['done']}/{after['total']}")

    # A job file the coordinator must refuse: the page shows its reason.
    bad = os.path.join(OUT, "invalid-job.toml")
    with open(bad, "w") as f:
        f.write('no_such_setting = 1\n')
    root = page.call("DOM.getDocument")["root"]["nodeId"]
    node = page.call("DOM.querySelector", nodeId=root, selector="#submit-file")["nodeId"]
    page.call("DOM.setFileInputFiles", files=[os.path.abspath(bad)], nodeId=node)
    page.eval("document.getElementById('submit-button').click(), true")
    deadline = time.time() + TIMEOUT_S
    result = ""
    while time.time() < deadline:
        result = page.eval("(() => { const m = document.getElementById('submit-result');"
                           " return m.className.includes('error') ? m.textContent : ''; })()")
        if result:
            break
        time.sleep(0.25)
    if not result:
        fail("submitting an invalid job file showed no error")
    print("ok: an invalid upload is refused with: " + result)

    dom = page.eval("document.documentElement.outerHTML")
    print("ok: DOM " + save("dashboard.html", dom.encode()))


main()
