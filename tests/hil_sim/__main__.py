"""`python -m tests.hil_sim {run|compare|sweep|bootloader} ...`: the host-side simulator's commands."""
import signal
import sys

COMMANDS = {
    "run": "tests.hil_sim.cli",
    "compare": "tests.hil_sim.cli",
    "sweep": "tests.hil_sim.sweep",
    "bootloader": "tests.hil_sim.bootloader",
}


class Terminated(BaseException):
    """SIGTERM as an exception, so every `finally` runs (the sim's /dev/shm block, the MCU build,
    the vehicle program): the default action would end the process with none of them."""


def _on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)     # a second SIGTERM must not cut the clean-up short
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        print("usage: python -m tests.hil_sim {run|compare|sweep|bootloader} [options]  (--help on each)",
              file=sys.stderr)
        return 2
    module = __import__(COMMANDS[argv[0]], fromlist=["main"])
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return module.main(argv[1:], command=argv[0])
    except Terminated:
        print(f"hil_sim {argv[0]}: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM


if __name__ == "__main__":
    sys.exit(main())
