"""Size of each script: lines in all, code lines, and code lines before the divider.

Code lines are the lines that are not blank, not only a comment and not part of a docstring (a string that stands
alone as the first statement of the module, a class or a function, or under an Args field). The divider is the line
`# === Beyond the algorithm ===`: what stands before it is the algorithm, what follows it the machinery. Also the
line of the first nn.Module class and of `def run_stage1` (how far a reader goes to the first network and to the
stage-1 loop), and the lines of `diff` between the scripts of a family (what differs between their algorithms).
The targets (issue 33): at most 1200 lines, 460 code lines before the divider, the first network before line 160,
run_stage1 before line 480; diffs of at most 320 (TD3: MLP / LSTM) and 520 (SAC: state / RGB) lines.

    python benchmarks/script_size.py               # the four scripts
    python benchmarks/script_size.py td3_accel_mlp.py
"""

import ast
import difflib
import io
import os
import subprocess
import sys
import tokenize

DIVIDER = "# === Beyond the algorithm ==="
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("td3_accel_mlp.py", "td3_accel_lstm_pomdp.py", "sac_accel_state.py", "sac_accel_rgb.py")
FAMILIES = (("td3_accel_mlp.py", "td3_accel_lstm_pomdp.py"), ("sac_accel_state.py", "sac_accel_rgb.py"))


def docstring_lines(tree: ast.AST) -> set[int]:
    """Line numbers of every string that stands alone as a statement (docstrings, field docs)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            lines.update(range(node.lineno, node.end_lineno + 1))
    return lines


def code_lines(source: str) -> set[int]:
    """Line numbers that hold a token other than a comment, a newline or an indent, less the docstrings."""
    lines = set()
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type not in (tokenize.COMMENT, tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT):
            lines.update(range(token.start[0], token.end[0] + 1))
    return lines - docstring_lines(ast.parse(source))


def sizes(path: str) -> tuple[int, int, int | None, int | None, int | None]:
    """(lines, code lines, code lines before the divider, line of the first nn.Module, line of def run_stage1)."""
    source = open(path).read()
    all_lines = source.splitlines()
    code = code_lines(source)
    divider = next((i + 1 for i, line in enumerate(all_lines) if line.strip() == DIVIDER), None)
    before = None if divider is None else sum(1 for n in code if n < divider)
    body = ast.parse(source).body
    modules = [
        n.lineno for n in body if isinstance(n, ast.ClassDef) and any(ast.unparse(b).endswith("Module") for b in n.bases)
    ]
    stage1 = next((n.lineno for n in body if isinstance(n, ast.FunctionDef) and n.name == "run_stage1"), None)
    return len(all_lines), len(code), before, min(modules, default=None), stage1


def diff_lines(a: str, b: str) -> int:
    """Lines that `diff a b` prints (difflib's count, close to it, where there is no diff program)."""
    try:
        return len(subprocess.run(["diff", a, b], capture_output=True, text=True).stdout.splitlines())
    except FileNotFoundError:
        lines_a, lines_b = open(a).read().splitlines(), open(b).read().splitlines()
        opcodes = difflib.SequenceMatcher(None, lines_a, lines_b, autojunk=False).get_opcodes()
        return sum(1 + (i2 - i1) + (j2 - j1) + (t == "replace") for t, i1, i2, j1, j2 in opcodes if t != "equal")


def main(argv: list[str]) -> int:
    paths = argv or [os.path.join(REPO, s) for s in SCRIPTS]
    print(f"{'script':<26} {'lines':>6} {'code':>6} {'code before the divider':>24} {'first network':>14} {'run_stage1':>11}")
    for path in paths:
        if not os.path.isfile(path):
            print(f"error: no such file: {path}", file=sys.stderr)
            return 2
        total, code, before, network, stage1 = sizes(path)
        before = "(no divider)" if before is None else before
        print(f"{os.path.basename(path):<26} {total:>6} {code:>6} {before:>24} {network or '-':>14} {stage1 or '-':>11}")
    if not argv:
        for a, b in FAMILIES:
            print(f"diff {a} {b}: {diff_lines(os.path.join(REPO, a), os.path.join(REPO, b))} lines")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
