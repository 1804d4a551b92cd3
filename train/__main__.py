"""``python -m train [--preset paper|quick|smoke] [--resume] [--<field> VALUE ...]`` — see ``--help``."""

from __future__ import annotations

import json
import shlex
import sys

from train import config as config_lib
from train import run as run_lib


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg, ns = config_lib.parse_args(argv)
    except ValueError as e:
        print(f"python -m train: error: {e}", file=sys.stderr)
        return 2
    print(run_lib.describe(cfg), flush=True)
    summary = run_lib.run(cfg, resume=ns.resume, command="python -m train " + shlex.join(argv))
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
