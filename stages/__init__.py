"""Thin DVC stage entry points: `python -m stages.<name>`; the work is done by the diwa library."""
import os
import sys

# While the flow runs, `python -m stages.X ...` runs in a fork of its stage server, which has torch and
# MLflow imported already (pipelines/prefork.py); without a server this returns and the stage runs here.
if (os.environ.get("DIWA_STAGE_SERVER") and sys.orig_argv[1:2] == ["-m"] and len(sys.orig_argv) > 2
        and sys.orig_argv[2].startswith("stages.")):
    from pipelines.prefork import hand_off

    hand_off(os.environ["DIWA_STAGE_SERVER"], sys.orig_argv[2], sys.orig_argv[3:])
