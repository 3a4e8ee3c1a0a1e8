"""`python -m firmware [run|check|install|uninstall] ...`: the vehicle program's entry point.

With no sub-command (or `run`) it runs the main loop. Sub-commands are imported only when used, so
the vehicle's start-up pays only for the loop.
"""
import sys

COMMANDS = {
    "run": "firmware.loop",
    "check": "firmware.check",
    "install": "firmware.install",
    "uninstall": "firmware.install",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = argv[0] if argv and argv[0] in COMMANDS else "run"
    if argv and argv[0] == name:
        argv = argv[1:]
    module = __import__(COMMANDS[name], fromlist=["main"])
    return module.main(argv, command=name)


if __name__ == "__main__":
    sys.exit(main())
