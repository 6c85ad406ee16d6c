"""The HTTP traffic of N open dashboards, from one process, until SIGTERM: for each, the
live view of one session (SSE, read to the end) and, each second, the session list and
that session's status on a kept-alive connection, as the pages make them. Prints the
live events received at exit.

    python3 scripts/dashboard_load.py HOST:PORT SESSION [SESSION ...]
"""

import http.client
import signal
import sys
import threading
import time

stop = threading.Event()
events = [0]
lock = threading.Lock()


def live(address, session):
    connection = http.client.HTTPConnection(address, timeout=10)
    connection.request("GET", f"/api/v1/sessions/{session}/live")
    response = connection.getresponse()
    while not stop.is_set():
        line = response.fp.readline()
        if not line:
            break
        if line.startswith(b"event: update"):
            with lock:
                events[0] += 1


def poll(address, session):
    connection = http.client.HTTPConnection(address, timeout=10)
    while not stop.wait(1.0):
        for path in ("/api/v1/sessions", f"/api/v1/sessions/{session}"):
            connection.request("GET", path)
            connection.getresponse().read()


def main():
    address, sessions = sys.argv[1], sys.argv[2:]
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    threads = [threading.Thread(target=target, args=(address, session), daemon=True)
               for session in sessions for target in (live, poll)]
    for thread in threads:
        thread.start()
    while not stop.wait(0.2):
        pass
    print(events[0], flush=True)


if __name__ == "__main__":
    main()
