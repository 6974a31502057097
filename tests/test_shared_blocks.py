"""Definitions marked `# shared` (at the end of their def or class line) are the same code in every script that has them.

Like transformers' `# Copied from` check: a fix to a shared mechanism (windows, buffers, checkpoints, the
switch rules, ...) in one script must reach all of them, and a diff of two scripts shows only what differs
between their algorithms. A definition whose name another script marks as shared is either marked shared too
(and then identical) or marked `# own version: <reason>`: no copy drifts unseen.
"""

import ast
import os

from tests.conftest import REPO, SCRIPTS

MARKER = "  # shared"  # ends the def or class line of a shared definition
OWN = "# own version: "  # the line above a definition that differs on purpose, with the reason


def definitions(name):
    """{top-level name: (marked shared, the line above it, source)} of one script."""
    source = open(os.path.join(REPO, f"{name}.py")).read()
    lines = source.splitlines()
    found = {}
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            above = lines[first - 2].strip() if first >= 2 else ""
            shared = lines[node.lineno - 1].endswith(MARKER)
            found[node.name] = (shared, above, "\n".join(lines[first - 1 : node.end_lineno]))
    return found


def shared_blocks(name):
    """{top-level name: source} of the marked definitions of one script."""
    return {n: source for n, (shared, _, source) in definitions(name).items() if shared}


def test_every_marker_ends_the_line_of_a_top_level_definition():
    for name in SCRIPTS:
        lines = open(os.path.join(REPO, f"{name}.py")).read().splitlines()
        defs = definitions(name).values()
        markers = sum(line.endswith(MARKER) for line in lines)
        own = sum(line.strip().startswith(OWN) for line in lines)
        assert markers == sum(shared for shared, _, _ in defs), f"{name}: a shared marker ends a line that is no top-level def"
        assert own == sum(above.startswith(OWN) for _, above, _ in defs), f"{name}: an own-version marker is not above a def"


def test_the_template_shares_the_mechanisms_every_script_needs():
    blocks = shared_blocks("td3_accel_mlp")
    for needed in ("UsageError", "resolve_args", "validate", "ContextWindow", "TrajectoryBuffer", "ReplayBuffer",
                   "LossMonitor", "play_episodes", "load_checkpoint", "why_stage1_ends", "RunState", "Rollout", "hand_over",
                   "stopping_safely", "write_checkpoint", "resume_or_start", "run_evaluation", "Logger", "train", "main"):  # fmt: skip
        assert needed in blocks, needed


def test_shared_blocks_are_identical_in_every_script():
    reference = {}  # name -> (script, source) of the first script that marks it
    for name in SCRIPTS:
        for block, source in shared_blocks(name).items():
            first, expected = reference.setdefault(block, (name, source))
            assert source == expected, f"{name}.{block} differs from {first}.{block} (both marked shared)"


def test_a_copy_of_a_shared_block_is_marked_shared_or_says_why_it_is_its_own():
    shared_names = {block for name in SCRIPTS for block in shared_blocks(name)}
    for name in SCRIPTS:
        for block, (shared, above, _) in definitions(name).items():
            if block in shared_names:
                own = above.startswith(OWN) and len(above) > len(OWN) + 3
                assert shared or own, (
                    f"{name}.{block}: another script marks {block} as shared; mark it shared (identical) "
                    f"or '{OWN}<why it differs>'"
                )


# Shared module-level statements (no definition to mark): every script that has them holds them word for word.
SHARED_LINES = {
    "the fused Adam": (tuple(SCRIPTS), "adam = functools.partial(", "adam = functools.partial("),
    "--help's env-family sentence": (("td3_accel_mlp", "sac_accel_state", "sac_accel_rgb"), "Args.__doc__ +=", ")"),
}


def test_shared_lines_outside_shared_definitions_are_the_same_words():
    def excerpt(name, first, last):
        lines = open(os.path.join(REPO, f"{name}.py")).read().splitlines()
        start = next((i for i, line in enumerate(lines) if line.strip().startswith(first)), None)
        assert start is not None, f"{name}: no line starts with {first!r}"
        end = next(i for i in range(start, len(lines)) if lines[i].strip().startswith(last))
        return "\n".join(lines[start : end + 1])

    for what, (names, first, last) in SHARED_LINES.items():
        expected = excerpt(names[0], first, last)
        for name in names[1:]:
            assert excerpt(name, first, last) == expected, f"{name}: {what} differs from {names[0]}'s"
