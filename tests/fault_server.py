"""A fork server for the kill tests (tests/test_faults.py): imports the commands once, then runs each request
in a forked child whose PID it prints, so that a test can SIGKILL a run at any moment without paying the
commands' import time for every run. Requests and answers are JSON lines on stdin/stdout."""

import json
import os
import sys

import calib.cli
import reconstruct.cli
import reconstruct.scan  # noqa: F401  (imported before any fork)
import reconstruct.stripe_fit  # noqa: F401

MAINS = {"reconstruct": reconstruct.cli.main, "calibrate": calib.cli.main}

for line in sys.stdin:
    req = json.loads(line)
    pid = os.fork()
    if pid == 0:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.dup2(null, 2)
        try:
            rc = MAINS[req["cmd"]](req["argv"])
        except SystemExit as e:
            rc = e.code
        except BaseException:
            rc = 99
        os._exit(int(rc or 0))
    print(json.dumps({"pid": pid}), flush=True)
    _, status = os.waitpid(pid, 0)
    print(json.dumps({"status": status}), flush=True)
