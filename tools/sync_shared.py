"""Copy each `# shared` definition of td3_accel_mlp.py (or of --source) over the same-named marked one of the others.

The shared blocks are the same code in every script (tests/test_shared_blocks.py checks it): edit one copy, then

    python tools/sync_shared.py                      # td3_accel_mlp.py -> the three other scripts
    python tools/sync_shared.py --source sac_accel_state.py sac_accel_rgb.py
"""

import argparse
import ast
import os

MARKER = "  # shared"  # ends the def or class line
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("td3_accel_mlp.py", "td3_accel_lstm_pomdp.py", "sac_accel_state.py", "sac_accel_rgb.py")


def blocks(source: str) -> dict[str, tuple[int, int]]:
    """{name: (first line index, end line index)} of the top-level definitions marked shared."""
    lines, found = source.splitlines(), {}
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and lines[node.lineno - 1].endswith(MARKER):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            found[node.name] = (first - 1, node.end_lineno)
    return found


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("targets", nargs="*", help="scripts to update (default: all but the source)")
    parser.add_argument("--source", default="td3_accel_mlp.py")
    options = parser.parse_args()
    source = open(os.path.join(REPO, options.source)).read()
    shared = {name: source.splitlines()[a:b] for name, (a, b) in blocks(source).items()}
    for target in options.targets or [s for s in SCRIPTS if s != options.source]:
        path = os.path.join(REPO, target)
        text = open(path).read()
        lines, changed = text.splitlines(), []
        for name, (a, b) in sorted(blocks(text).items(), key=lambda item: -item[1][0]):
            if name in shared and lines[a:b] != shared[name]:
                lines[a:b], changed = shared[name], changed + [name]
        open(path, "w").write("\n".join(lines) + "\n")
        print(f"{target}: updated {', '.join(sorted(changed)) or 'nothing'}")


if __name__ == "__main__":
    main()
