#!/usr/bin/env python3
"""Runs `cargo test` (or any libtest run) with a per-test time limit.

    python3 scripts/test-watchdog.py --per-test 900 -- cargo test --release

libtest says `test NAME has been running for over 60 seconds` once a test passes 60 s and
`test NAME ... ok` (or FAILED, ignored) when it ends. The watchdog passes every line
through, keeps the start of each test that has run over 60 s, and when one runs past the
limit it names the test, kills the whole run (its process group) and exits 124, so a hung
test fails the run at once instead of holding CI until CI's own limit. Otherwise the exit
status is the command's.
"""

import argparse
import os
import re
import signal
import subprocess
import sys
import threading
import time

SLOW = re.compile(r"^test (\S+) has been running for over (\d+) seconds")
ENDED = re.compile(r"^test (\S+) \.\.\. ")
BINARY = re.compile(r"^\s*Running ")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-test", type=float, default=900.0, help="seconds one test may run (default 900)")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- then the test command")
    args = ap.parse_args()
    cmd = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not cmd:
        ap.error("no command given (put it after --)")
    if args.per_test <= 60:
        ap.error("--per-test must exceed libtest's 60 s report")

    child = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True, bufsize=0
    )
    running: dict[str, float] = {}
    lock = threading.Lock()

    def read() -> None:
        for raw in iter(child.stdout.readline, b""):
            sys.stdout.buffer.write(raw)
            sys.stdout.buffer.flush()
            line = raw.decode("utf-8", "replace")
            with lock:
                if m := SLOW.match(line):
                    running[m.group(1)] = time.monotonic() - float(m.group(2))
                elif m := ENDED.match(line):
                    running.pop(m.group(1), None)
                elif BINARY.match(line):
                    running.clear()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while child.poll() is None:
        time.sleep(1.0)
        now = time.monotonic()
        with lock:
            over = [(name, now - t0) for name, t0 in running.items() if now - t0 > args.per_test]
        if over:
            name, secs = over[0]
            print(
                f"\ntest-watchdog: test {name} has run {secs:.0f} s, over the per-test limit of "
                f"{args.per_test:.0f} s; stopping the run",
                file=sys.stderr,
                flush=True,
            )
            os.killpg(child.pid, signal.SIGKILL)
            child.wait()
            return 124
    reader.join(timeout=5.0)
    return child.returncode


if __name__ == "__main__":
    sys.exit(main())
