"""Stage env_info: what params env.name is made of → data/env.json (always run; its content decides).

The sha256 of an imported env module's source files and the versions of the env's packages (PlayTable:
mujoco). The stages that build the env depend on data/env.json, so they re-run when the external module is
edited or its simulator upgraded, and only then: DVC compares the file's hash, not this stage's run.
"""
from __future__ import annotations

from typing import Sequence

from diwa import paths
from diwa.config import load_stage_params
from diwa.envs.provenance import env_fingerprint
from stages.common import parse_args, repo_root, run_main, write_json


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(__doc__.splitlines()[0], argv)
    params = load_stage_params(args.params, ["env"], args.overrides)
    record = env_fingerprint(params.env.name)
    write_json(repo_root() / paths.ENV_INFO, record)
    print(f"{paths.ENV_INFO}: {record['spec_name']}, {len(record.get('sources', {}))} source file(s), "
          + (", ".join(f"{k} {v}" for k, v in record["packages"].items()) or "no packages declared"))


if __name__ == "__main__":
    run_main(main)
