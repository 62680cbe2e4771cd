"""``python -m bpmjax``: the ``bpmjax`` command (``bpmjax.cli.main``), with its exit code."""
import sys

from bpmjax.cli import main

if __name__ == "__main__":
    sys.exit(main())
