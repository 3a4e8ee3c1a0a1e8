"""`python -m tests.hil_sim {run|compare|bootloader} ...`: the host-side simulator's commands."""
import sys

COMMANDS = {
    "run": "tests.hil_sim.cli",
    "compare": "tests.hil_sim.cli",
    "bootloader": "tests.hil_sim.bootloader",
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print("usage: python -m tests.hil_sim {run|compare|bootloader} [options]  (--help on each)",
              file=sys.stderr)
        return 2
    module = __import__(COMMANDS[argv[0]], fromlist=["main"])
    return module.main(argv[1:], command=argv[0])


if __name__ == "__main__":
    sys.exit(main())
