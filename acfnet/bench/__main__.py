"""``python -m acfnet.bench {losses,model,upsample} [options]`` — benchmarks that print what they measured, on what."""

from __future__ import annotations

import pkgutil
import sys

#: Sub-command → ``module:function`` (imported only when chosen); the function takes the remaining arguments.
COMMANDS = {"losses": "acfnet.bench.losses:main", "model": "acfnet.bench.model:main_model",
            "upsample": "acfnet.bench.upsample:main"}


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        asked = bool(argv) and argv[0] in ("-h", "--help")
        print(f"usage: python -m acfnet.bench {{{','.join(COMMANDS)}}} [options]  (--help after the name for options)",
              file=sys.stdout if asked else sys.stderr)
        raise SystemExit(0 if asked else 2)
    status = pkgutil.resolve_name(COMMANDS[argv[0]])(argv[1:])
    raise SystemExit(status if isinstance(status, int) else 0)


if __name__ == "__main__":
    main()
