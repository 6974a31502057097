"""The smallest real run of each script, both stages with updates: the fast tier's end-to-end check.

The full suite's tests/test_end_to_end.py (and tests/test_rgb.py for images) check what each mechanism does in
such runs; this one only proves that every script still runs from the command line's main() to final.pt.
"""

import pytest

from tests.conftest import RGB_TINY, load_checkpoint_file, run_script

pytestmark = pytest.mark.smoke


def test_each_script_runs_both_stages_to_its_final_checkpoint(script, spec, tmp_path, monkeypatch, request):
    if spec["gym_env"] is None:
        request.getfixturevalue("maniskill_ok")
        argv = [*RGB_TINY, "--env-id", spec["maniskill_env"], "--stage1-steps", "60", "--stage2-steps", "20",
                "--learning-starts", "30", "--bc-frequency", "30", "--bc-batch-size", "16", "--buffer-size", "200",
                "--stage2-buffer-size", "100"]  # fmt: skip
    else:
        argv = ["--env-id", spec["gym_env"], "--stage1-steps", "250", "--stage2-steps", "50", *spec["tiny"]]
    code, run_dir = run_script(script, argv, tmp_path, monkeypatch)
    assert code == 0
    final = load_checkpoint_file(run_dir, "final")
    assert final["run"]["stage"] == 2 and final["run"]["bc_steps"] > 0 and final["run"]["update_count"] > 0
