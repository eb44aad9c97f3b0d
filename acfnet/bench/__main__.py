"""``python -m acfnet.bench {losses,model,upsample} [options]`` — benchmarks that print what they measured, on what."""

from __future__ import annotations

import sys


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in {"losses", "model", "upsample"}:
        asked = bool(argv) and argv[0] in ("-h", "--help")
        print("usage: python -m acfnet.bench {losses,model,upsample} [options]  (--help after the name for options)",
              file=sys.stdout if asked else sys.stderr)
        raise SystemExit(0 if asked else 2)
    name, rest = argv[0], argv[1:]
    if name == "losses":
        from acfnet.bench.losses import main as run
    elif name == "model":
        from acfnet.bench.model import main_model as run
    else:
        from acfnet.bench.upsample import main as run
    status = run(rest)
    raise SystemExit(status if isinstance(status, int) else 0)


if __name__ == "__main__":
    main()
