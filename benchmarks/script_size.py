"""Size of each script: lines in all, code lines, and code lines before the divider.

Code lines are the lines that are not blank, not only a comment and not part of a docstring (a string that stands
alone as the first statement of the module, a class or a function, or under an Args field). The divider is the line
`# === Beyond the algorithm ===`: what stands before it is the algorithm, what follows it the machinery.

    python benchmarks/script_size.py               # the four scripts
    python benchmarks/script_size.py td3_accel_mlp.py
"""

import ast
import io
import os
import sys
import tokenize

DIVIDER = "# === Beyond the algorithm ==="
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = ("td3_accel_mlp.py", "td3_accel_lstm_pomdp.py", "sac_accel_state.py", "sac_accel_rgb.py")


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


def sizes(path: str) -> tuple[int, int, int | None]:
    source = open(path).read()
    all_lines = source.splitlines()
    code = code_lines(source)
    divider = next((i + 1 for i, line in enumerate(all_lines) if line.strip() == DIVIDER), None)
    before = None if divider is None else sum(1 for n in code if n < divider)
    return len(all_lines), len(code), before


def main(argv: list[str]) -> int:
    paths = argv or [os.path.join(REPO, s) for s in SCRIPTS]
    print(f"{'script':<26} {'lines':>6} {'code':>6} {'code before the divider':>24}")
    for path in paths:
        if not os.path.isfile(path):
            print(f"error: no such file: {path}", file=sys.stderr)
            return 2
        total, code, before = sizes(path)
        print(f"{os.path.basename(path):<26} {total:>6} {code:>6} {'(no divider)' if before is None else before:>24}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
