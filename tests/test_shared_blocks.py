"""Blocks marked `# shared: keep identical across scripts` are the same code in every script.

Like transformers' `# Copied from` check: a fix to a shared mechanism (windows, buffers, checkpoints, the
switch rules, ...) in one script must reach all of them, and a diff of two scripts shows only what differs
between their algorithms.
"""

import ast
import os

from tests.conftest import REPO, SCRIPTS

MARKER = "# shared: keep identical across scripts"


def shared_blocks(name):
    """{top-level name: source} of the marked definitions of one script."""
    path = os.path.join(REPO, f"{name}.py")
    source = open(path).read()
    lines = source.splitlines()
    blocks = {}
    for node in ast.parse(source).body:
        if not isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            continue
        first = min([node.lineno] + [d.lineno for d in node.decorator_list])
        if first >= 2 and lines[first - 2].strip() == MARKER:
            blocks[node.name] = "\n".join(lines[first - 1 : node.end_lineno])
    return blocks


def test_every_marker_stands_before_a_definition():
    for name in SCRIPTS:
        lines = open(os.path.join(REPO, f"{name}.py")).read().splitlines()
        markers = sum(line.strip() == MARKER for line in lines)
        assert markers == len(shared_blocks(name)), f"{name}: a marker is not directly above a def or class"


def test_the_template_shares_the_mechanisms_every_script_needs():
    blocks = shared_blocks("td3_accel_mlp")
    for needed in ("UsageError", "resolve_args", "validate", "ContextWindow", "TrajectoryBuffer", "ReplayBuffer",
                   "LossMonitor", "evaluate", "save_checkpoint", "load_checkpoint", "switch_reason", "RunState",
                   "Rollout", "StopRequest", "write_checkpoint", "run_evaluation", "main"):  # fmt: skip
        assert needed in blocks, needed


def test_shared_blocks_are_identical_in_every_script():
    template = shared_blocks("td3_accel_mlp")
    for name in SCRIPTS:
        blocks = shared_blocks(name)
        for block, source in blocks.items():
            if block in template:
                assert source == template[block], f"{name}.{block} differs from td3_accel_mlp.{block}"
