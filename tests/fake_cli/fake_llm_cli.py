"""A stand-in for the claude / gemini / codex CLIs, driven by environment variables.

``FAKE_CLI_MODE``: ``reply`` (default: print ``FAKE_CLI_REPLY`` or the contents of ``FAKE_CLI_REPLY_FILE``),
``hang`` (fork a helper that holds stdout open, then block forever: only a process-group kill ends it),
``fail`` (print to stderr, exit 3), ``empty`` (print nothing), ``huge`` (print ``FAKE_CLI_HUGE_BYTES``
bytes), ``echo`` (print the prompt back).  ``FAKE_CLI_LOG``: a file that receives one JSON line with
the argv (minus the program path) and the stdin text, so tests can check the invocation.
``FAKE_CLI_EXPECT``: a JSON list; if given and argv differs, exit 64 (wrong invocation).
"""
import json
import os
import signal
import sys


def main() -> int:
    prog = os.environ.get("FAKE_CLI_PROG", os.path.basename(sys.argv[0]))
    args = sys.argv[1:]
    prompt = sys.stdin.read()
    log = os.environ.get("FAKE_CLI_LOG")
    if log:
        with open(log, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"prog": prog, "args": args, "stdin": prompt}) + "\n")
    expect = os.environ.get("FAKE_CLI_EXPECT")
    if expect is not None and json.loads(expect) != args:
        print(f"{prog}: unexpected arguments {args!r}", file=sys.stderr)
        return 64
    mode = os.environ.get("FAKE_CLI_MODE", "reply")
    if mode == "hang":
        if os.fork() == 0:  # a helper that inherits stdout and would keep the pipe open
            signal.pause()
            os._exit(0)
        signal.pause()
        return 0
    if mode == "fail":
        print(f"{prog}: simulated failure (quota exceeded)", file=sys.stderr)
        return 3
    if mode == "empty":
        return 0
    if mode == "huge":
        sys.stdout.write("x" * int(os.environ.get("FAKE_CLI_HUGE_BYTES", "5000000")))
        return 0
    if mode == "echo":
        sys.stdout.write(prompt)
        return 0
    reply = os.environ.get("FAKE_CLI_REPLY")
    if reply is None and os.environ.get("FAKE_CLI_REPLY_FILE"):
        with open(os.environ["FAKE_CLI_REPLY_FILE"], encoding="utf-8") as fh:
            reply = fh.read()
    sys.stdout.write(reply if reply is not None else '{"mode": "physics", "inject_ids": [], "reason": "fake"}')
    return 0


if __name__ == "__main__":
    sys.exit(main())
