"""``python -m mpam_codegen``: the command line (cli.py); an interrupt or a failure while it loads is one line too."""
import os
import sys
import traceback

try:
    from .cli import main
except KeyboardInterrupt:
    print("error: interrupted", file=sys.stderr)
    raise SystemExit(130)
except Exception as exc:  # e.g. a dependency missing from the environment
    if os.environ.get("MPAM_CODEGEN_DEBUG", "") not in ("", "0"):
        traceback.print_exc()
    print(f"error: internal error: {type(exc).__name__}: {' '.join(str(exc).split())} "
          "(set MPAM_CODEGEN_DEBUG=1 for the traceback)", file=sys.stderr)
    raise SystemExit(2)

raise SystemExit(main())
