"""The code examples of README.md and docs/python.md run as written against a real server,
so they cannot rot (issue 22, item 10).

Python: every ```python block of both files runs on a fresh server of its own (started as in
conftest.py, port 0), so the map names the examples use ("etna", "quickstart") are taken
as written. The only change made to an example is its server address: "127.0.0.1:50051"
and "localhost:50051" become that server's gRPC address.

- README.md: each block stands alone (a reader pastes it into a fresh interpreter).
- docs/python.md: the file is one session. A block runs in the namespace the blocks before
  it left (the Errors block uses `c`, `np` and the "quickstart" map of the worked
  example), so the test of block i first runs blocks 0..i-1; each of those has its own test
  too, and a failure names the block (file and line) it came from.

What an example claims is checked: a trailing comment on an expression statement (or on the
last line of a one-name assignment) that is `# -> VALUE` or a bare Python literal
(`# "INVALID_ARGUMENT"`) becomes an assertion that the expression (or the name) equals
VALUE. `# -> ≈ VALUE` compares numerically (`np.allclose`, atol APPROX_ATOL), and
`[1, 2, ..., 50]` stands for the arithmetic run it abbreviates. Each claim must also be
reached (a claim inside `except` whose `try` did not raise fails). A `# -> ...` comment
that does not parse fails the test, rather than be skipped. Blocks that claim nothing in
comments get a check in POST_CHECKS; in any case an exception fails the test.

Shell: README's "Worked example (CLI)" has two ```sh blocks, the CLI session and the same
over REST. They run with bash (`set -euo pipefail`) in a temporary directory against one
fresh server: `cargo build ... placedb-cli` is skipped, `cli=target/release/placedb-cli`
becomes the debug CLI ($PLACEDB_CLI, else target/debug/placedb-cli) with `--server` the
server's gRPC address, `localhost:8080` its HTTP address, and `curl` a function that adds
`--fail-with-body` (an HTTP error fails the script). Each command's output is checked.

SKIPPED_PYTHON is the allow-list of ```python blocks that do not run (none at present); an
entry that names no block fails.
"""

from __future__ import annotations

import ast
import io
import json
import os
import re
import shutil
import subprocess
import sys
import tokenize
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, Iterator, List, Optional, Tuple

import numpy as np
import pytest
from conftest import REPO, Server, built

import placedb

DOCS = ("README.md", "docs/python.md")
# Files whose ```python blocks form one session (see the module docstring).
SESSION_FILES = {"docs/python.md"}
# (file, heading) -> why that ```python block does not run. Keep it small and explicit.
SKIPPED_PYTHON: Dict[Tuple[str, str], str] = {}
DOC_GRPC_ADDRESSES = ("127.0.0.1:50051", "localhost:50051")
APPROX_ATOL = 1e-2
CLI_HEADING = "Worked example (CLI)"


# -- the markdown ------------------------------------------------------------------------


@dataclass
class Block:
    file: str  # relative to the repository root
    heading: str  # the nearest heading above the block
    line: int  # 1-based line of the block's first code line
    lang: str
    code: str

    @property
    def label(self) -> str:
        return f"{self.file}:{self.line} ({self.heading})"

    @property
    def test_id(self) -> str:
        slug = re.sub(r"[^A-Za-z0-9]+", "-", self.heading).strip("-").lower()
        return f"{self.file}:L{self.line}:{slug}"


FENCE = re.compile(r"^(?P<indent> {0,3})(?P<fence>`{3,}|~{3,})\s*(?P<info>[^`\s]*)")
HEADING = re.compile(r"^ {0,3}#{1,6}\s+(?P<text>.*?)\s*#*\s*$")


def fenced_blocks(file: str) -> List[Block]:
    """Every fenced code block of ``file``, with the heading it sits under."""
    lines = (REPO / file).read_text(encoding="utf-8").splitlines()
    out: List[Block] = []
    heading = "(top)"
    i = 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if m is None:
            h = HEADING.match(lines[i])
            if h:
                heading = h.group("text")
            i += 1
            continue
        fence, lang, start = m.group("fence"), m.group("info").lower(), i + 1
        close = re.compile(r"^ {0,3}" + re.escape(fence[0]) + "{" + str(len(fence)) + r",}\s*$")
        j = start
        while j < len(lines) and not close.match(lines[j]):
            j += 1
        assert j < len(lines), f"{file}:{i + 1}: unclosed code fence"
        out.append(Block(file, heading, start + 1, lang, "\n".join(lines[start:j]) + "\n"))
        i = j + 1
    return out


def python_blocks() -> List[Block]:
    return [b for f in DOCS for b in fenced_blocks(f) if b.lang in ("python", "py")]


# -- running a Python block -------------------------------------------------------------


def _expand(value: Any) -> Any:
    """``[1, 2, ..., 50]`` -> the arithmetic run it abbreviates (lists and tuples, nested)."""
    if isinstance(value, (list, tuple)):
        items = [_expand(v) for v in value]
        if Ellipsis in items:
            k = items.index(Ellipsis)
            head, tail = items[:k], items[k + 1 :]
            assert len(head) >= 2 and len(tail) == 1 and all(isinstance(x, int) for x in (*head, *tail)), (
                f"can only expand [a, b, ..., z] of ints, not {value!r}"
            )
            step = head[1] - head[0]
            items = list(range(head[0], tail[0] + (1 if step > 0 else -1), step))
            assert items[: len(head)] == head, f"{value!r} is not an arithmetic run"
        return type(value)(items)
    return value


@dataclass
class Claim:
    line: int  # in the block
    text: str
    expected: Any
    approx: bool


def _claim(comment: str, line: int) -> Optional[Claim]:
    """The claim of a trailing comment, or None for an ordinary comment."""
    text = comment.lstrip("#").strip()
    arrow = text.startswith("->")
    body = text[2:].strip() if arrow else text
    approx = body.startswith("≈")
    if approx:
        body = body[1:].strip()
    try:
        expected = _expand(ast.literal_eval(body))
    except (ValueError, SyntaxError, TypeError):
        if arrow:
            raise AssertionError(f"line {line}: cannot read the claimed value of {comment!r}") from None
        return None
    return Claim(line, comment, expected, approx)


def _trailing_comments(code: str) -> Dict[int, str]:
    """Line -> its comment, for comments that follow code on their line."""
    out: Dict[int, str] = {}
    code_rows = set()
    skip = {tokenize.NL, tokenize.NEWLINE, tokenize.INDENT, tokenize.DEDENT, tokenize.COMMENT, tokenize.ENDMARKER}
    for tok in tokenize.generate_tokens(io.StringIO(code).readline):
        if tok.type == tokenize.COMMENT and tok.start[0] in code_rows:
            out[tok.start[0]] = tok.string
        elif tok.type not in skip:
            code_rows.update(range(tok.start[0], tok.end[0] + 1))
    return out


class _Instrument(ast.NodeTransformer):
    """Turns each claimed statement into itself plus ``__claim__(value, index)``."""

    def __init__(self, comments: Dict[int, str]) -> None:
        self.comments = comments
        self.claims: List[Claim] = []

    def _checked(self, node: ast.stmt) -> Optional[List[ast.stmt]]:
        comment = self.comments.get(node.end_lineno or node.lineno)
        if comment is None:
            return None
        claim = _claim(comment, node.end_lineno or node.lineno)
        if claim is None:
            return None
        index = ast.Constant(len(self.claims))
        self.claims.append(claim)
        if isinstance(node, ast.Expr):
            value: ast.expr = node.value
            pre: List[ast.stmt] = []
        else:
            assert isinstance(node, ast.Assign)
            value = ast.Name(node.targets[0].id, ast.Load())  # type: ignore[attr-defined]
            pre = [node]
        call = ast.Expr(ast.Call(ast.Name("__claim__", ast.Load()), [value, index], []))
        return [*pre, ast.copy_location(call, node)]

    def visit_Expr(self, node: ast.Expr) -> Any:
        return self._checked(node) or node

    def visit_Assign(self, node: ast.Assign) -> Any:
        if len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            return self._checked(node) or node
        return node

    def unread_arrows(self) -> List[int]:
        """Lines with a ``# -> ...`` comment no claim was made of (e.g. on a statement that
        is neither an expression nor a one-name assignment)."""
        claimed = {c.line for c in self.claims}
        return [row for row, text in self.comments.items() if text.lstrip("#").strip().startswith("->") and row not in claimed]


def _equal(actual: Any, expected: Any, approx: bool) -> bool:
    if approx:
        a = np.asarray(actual, dtype=np.float64)
        e = np.asarray(expected, dtype=np.float64)
        return a.shape == e.shape and bool(np.allclose(a, e, rtol=0, atol=APPROX_ATOL))
    if isinstance(actual, np.ndarray):
        return bool(np.array_equal(actual, np.asarray(expected)))
    return bool(actual == expected)


def run_python(block: Block, ns: Dict[str, Any], grpc_addr: str) -> None:
    """Runs ``block`` in ``ns`` with its server address replaced; asserts its claims."""
    code = block.code
    for addr in DOC_GRPC_ADDRESSES:
        code = code.replace(addr, grpc_addr)
    try:
        tree = ast.parse(code, filename=block.label)
        instrument = _Instrument(_trailing_comments(code))
        tree = ast.fix_missing_locations(instrument.visit(tree))
        unread = instrument.unread_arrows()
        assert not unread, f"`# -> ...` on lines {unread} of the block is not on an expression or a one-name assignment"
    except (SyntaxError, AssertionError) as e:
        raise AssertionError(f"{block.label}: {e}") from None
    ast.increment_lineno(tree, block.line - 1)  # tracebacks name the markdown line
    reached: List[int] = []

    def claim(actual: Any, index: int) -> None:
        c = instrument.claims[index]
        reached.append(index)
        assert _equal(actual, c.expected, c.approx), (
            f"{block.file}:{block.line - 1 + c.line}: the example says {c.text!r}, got {actual!r}"
        )

    ns["__claim__"] = claim
    exec(compile(tree, str(REPO / block.file), "exec"), ns)  # noqa: S102 - the docs' own examples
    missed = [instrument.claims[i] for i in range(len(instrument.claims)) if i not in reached]
    assert not missed, f"{block.label}: claims never reached: " + ", ".join(
        f"line {block.line - 1 + c.line} {c.text!r}" for c in missed
    )


def _readme_python_client(ns: Dict[str, Any]) -> None:
    # One place added; the query by its own descriptor finds it first, at distance ~0.
    assert ns["ids"] == [1], ns["ids"]
    hits = ns["hits"]
    assert [h.place_id for h in hits] == [1], hits
    assert hits[0].robot_id == "rover-a" and abs(hits[0].global_distance) < 1e-6, hits[0]
    assert ns["c"].get_map("etna").place_count == 1


# (file, heading) -> a check of what a block left in its namespace, for blocks whose
# comments claim nothing (or not enough).
POST_CHECKS: Dict[Tuple[str, str], Callable[[Dict[str, Any]], None]] = {
    ("README.md", "Python client"): _readme_python_client,
}


@pytest.fixture
def fresh_server(tmp_path: Path) -> Iterator[Server]:
    s = Server(tmp_path / "data")
    yield s
    assert s.stop() == 0, f"placedb did not exit cleanly on SIGTERM; see {s.log_path}"


PYTHON_BLOCKS = python_blocks()


def test_the_docs_have_python_examples() -> None:
    found = {b.file for b in PYTHON_BLOCKS}
    assert found == set(DOCS), f"no ```python block found in {set(DOCS) - found}"
    known = {(b.file, b.heading) for b in PYTHON_BLOCKS}
    stale = [k for k in (*SKIPPED_PYTHON, *POST_CHECKS) if k not in known]
    assert not stale, f"SKIPPED_PYTHON / POST_CHECKS name blocks that are not there: {stale}"


@pytest.mark.parametrize("block", PYTHON_BLOCKS, ids=[b.test_id for b in PYTHON_BLOCKS])
def test_python_example(block: Block, fresh_server: Server) -> None:
    why = SKIPPED_PYTHON.get((block.file, block.heading))
    if why:
        pytest.skip(f"{block.label}: {why}")
    ns: Dict[str, Any] = {"__name__": "__doc_example__"}
    try:
        if block.file in SESSION_FILES:
            for before in PYTHON_BLOCKS:
                if before is block:
                    break
                if before.file == block.file and (before.file, before.heading) not in SKIPPED_PYTHON:
                    run_python(before, ns, fresh_server.grpc)
        run_python(block, ns, fresh_server.grpc)
        check = POST_CHECKS.get((block.file, block.heading))
        if check is not None:
            check(ns)
    finally:
        for value in list(ns.values()):
            if isinstance(value, placedb.Client):
                value.close()


# -- README's worked example (CLI, then REST) -------------------------------------------


def _cli_binary() -> Path:
    return built("PLACEDB_CLI", "placedb-cli", "placedb-cli")


def _substitute(script: str, old: str, new: str, label: str) -> str:
    assert old in script, f"{label}: expected {old!r} in the example (did it change? update test_docs.py)"
    return script.replace(old, new)


def worked_example_blocks() -> Tuple[Block, Block]:
    sh = [b for b in fenced_blocks("README.md") if b.heading == CLI_HEADING and b.lang in ("sh", "bash", "shell")]
    assert len(sh) == 2, f"README.md: expected the CLI and the REST ```sh blocks under {CLI_HEADING!r}, found {len(sh)}"
    cli, rest = sh
    assert "$cli " in cli.code, f"{cli.label}: not the CLI session"
    assert all(
        line.startswith("curl ") for line in rest.code.splitlines() if line.strip()
    ), f"{rest.label}: not the curl block"
    return cli, rest


# Before each command, a marker line with the command's text (unexpanded, as written).
MARK = "@@@doc-command@@@ "
PREAMBLE = f"""set -euo pipefail
curl() {{ command curl --fail-with-body "$@"; }}
trap 'printf "\\n{MARK}%s\\n" "$BASH_COMMAND"' DEBUG
"""


def run_sh(block: Block, script: str, cwd: Path) -> Dict[str, str]:
    """Runs ``script`` (``block``'s code, substituted) with bash; returns each command's
    first line -> its stdout. Fails on a non-zero exit."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PLACEDB_")}
    out = subprocess.run(
        ["bash", "-c", PREAMBLE + script], cwd=cwd, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert out.returncode == 0, (
        f"{block.label} exited {out.returncode}\n--- script\n{script}\n--- stdout\n{out.stdout[-4000:]}"
        f"\n--- stderr\n{out.stderr[-4000:]}"
    )
    outputs: Dict[str, str] = {}
    for chunk in out.stdout.split("\n" + MARK)[1:]:
        command, _, text = chunk.partition("\n")
        outputs[command.strip()] = text.strip()
    return outputs


def _output(outputs: Dict[str, str], command: str, label: str) -> str:
    assert command in outputs, f"{label}: command {command!r} did not run; ran {list(outputs)}"
    return outputs[command]


def _json(outputs: Dict[str, str], command: str, label: str) -> Any:
    text = _output(outputs, command, label)
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        raise AssertionError(f"{label}: {command!r} printed no JSON: {text[:2000]!r}") from None


@dataclass
class WorkedExample:
    server: Server
    cwd: Path
    cli: Dict[str, str]


@pytest.fixture(scope="module")
def worked_example(tmp_path_factory: pytest.TempPathFactory) -> Iterator[WorkedExample]:
    """README's CLI session, run once against a fresh server (the REST block continues it)."""
    block, _ = worked_example_blocks()
    server = Server(tmp_path_factory.mktemp("docs-cli") / "data")
    try:
        cwd = tmp_path_factory.mktemp("docs-cli-cwd")
        script = _substitute(
            "\n" + block.code,
            "\ncargo build --release -p placedb-cli\n",
            "\n: skipped, the test uses the debug build\n",
            block.label,
        )
        script = _substitute(
            script, "\ncli=target/release/placedb-cli ", f'\ncli="{_cli_binary()} --server {server.grpc}" ', block.label
        )
        yield WorkedExample(server, cwd, run_sh(block, script, cwd))
    finally:
        assert server.stop() == 0, f"placedb did not exit cleanly on SIGTERM; see {server.log_path}"


def test_cli_worked_example(worked_example: WorkedExample) -> None:
    block, _ = worked_example_blocks()
    out, label = worked_example.cli, block.label
    made = _json(out, "$cli map create etna --channel umf:4:cosine --vision-dim 8", label)
    assert made["name"] == "etna", made
    assert made["schema"]["channels"] == [{"name": "umf", "dim": 4, "metric": "METRIC_COSINE"}], made
    assert made["schema"]["vision"] == {"descriptor_dim": 8, "keypoint_dim": 2}, made
    listed = _output(out, "$cli map list", label)
    assert re.search(r"^etna\s+0 places\b", listed, re.M), listed
    assert (worked_example.cwd / "places.jsonl").read_text().count("\n") == 3
    added = _output(out, "$cli place add etna places.jsonl", label)
    assert "added 3 places to etna" in added, added
    got = _json(out, "$cli place get etna 3", label)
    assert (got["id"], got["robot_id"], got["labels"]) == ("3", "rover-b", {"terrain": "lava"}), got
    assert got["global_descriptors"]["umf"]["values"] == pytest.approx([0.9, 0.1, 0, 0]), got
    top2 = _json(out, "$cli query etna --vector 1,0,0,0 --k 2", label)
    assert [h["place_id"] for h in top2["hits"]] == ["1", "3"], top2
    only_b = _json(out, "$cli query etna --vector 1,0,0,0 --robot rover-b", label)
    assert [(h["place_id"], h["robot_id"]) for h in only_b["hits"]] == [("3", "rover-b")], only_b


BAG_HEADING = "ROS 2: your own bag"


def test_bag_worked_example(tmp_path: Path) -> None:
    """README's "your own bag": demo bags written by tools/ros2/ros2_bags.py (PyPI rosbags),
    imported by two robots into one map, closures accepted and rover b aligned near its true
    offset."""
    pytest.importorskip("rosbags", reason="pip install rosbags (scripts/test-python does)")
    [block] = [b for b in fenced_blocks("README.md") if b.heading == BAG_HEADING and b.lang == "sh"]
    server = Server(tmp_path / "data")
    try:
        script = _substitute("\n" + block.code, "\ncli=target/release/placedb-cli\n",
                             f'\ncli="{_cli_binary()} --server {server.grpc}"\n', block.label)  # fmt: skip
        script = _substitute(script, "\npython3 tools/ros2/ros2_bags.py ",
                             f"\n{sys.executable} {REPO / 'tools' / 'ros2' / 'ros2_bags.py'} ", block.label)  # fmt: skip
        cwd = tmp_path / "cwd"
        cwd.mkdir()
        out, label = run_sh(block, script, cwd), block.label
    finally:
        assert server.stop() == 0, f"placedb did not exit cleanly on SIGTERM; see {server.log_path}"
    info = _output(out, "$cli bag info demo/rover_a", label)
    assert "/points" in info and "sensor_msgs/msg/PointCloud2" in info and "mcap" in info, info
    for robot, n in (("a", 8), ("b", 7)):
        text = _output(out, f"$cli bag import demo/rover_{robot} --map moon --robot {robot} --session day1 --k 3", label)
        summary = json.loads(text.splitlines()[-1])["summary"]
        assert summary["stored"] == n, summary
    accepted = [json.loads(line) for line in _output(out, "$cli closures list moon --state accepted --robot b", label).splitlines()]
    assert len(accepted) >= 3, accepted
    align = _json(out, "$cli closures align moon b", label)
    assert align["state"] == "ALIGNMENT_ALIGNED", align
    t = align["transform"]
    assert abs(t[3] - 10.0) < 0.5 and abs(t[7] - 5.0) < 0.5, t


def test_rest_worked_example(worked_example: WorkedExample) -> None:
    if shutil.which("curl") is None:
        pytest.skip("SKIPPED: curl is not installed, so README's REST block (Worked example) did not run")
    _, block = worked_example_blocks()
    http = worked_example.server.http
    script = _substitute(block.code, "localhost:8080", http, block.label)
    ran, label = run_sh(block, script, worked_example.cwd), block.label
    # The commands as written in the README -> their outputs.
    out = {command.replace(http, "localhost:8080"): text for command, text in ran.items()}
    stats = _json(out, "curl -s localhost:8080/v1/maps/etna/stats", label)
    assert stats["place_count"] == 3 and stats["per_robot"] == {"rover-a": 2, "rover-b": 1}, stats
    listed = _json(out, "curl -s 'localhost:8080/v1/maps/etna/places?robot=rover-a&limit=10'", label)
    assert [(p["id"], p["robot_id"]) for p in listed["places"]] == [("1", "rover-a"), ("2", "rover-a")], listed
    hits = _json(out, """curl -s -X POST localhost:8080/v1/maps/etna/query -d '{"global_descriptor":[1,0,0,0],"k":2}'""", label)
    assert [h["place_id"] for h in hits["hits"]] == ["1", "3"], hits
    deleted = _json(out, "curl -s -X DELETE 'localhost:8080/v1/maps/etna/places?robot=rover-b'", label)
    assert deleted["deleted"] == 1, deleted
    metrics = _output(out, "curl -s localhost:8080/metrics", label)
    assert re.search(r'^placedb_requests_total\{surface="http"', metrics, re.M), metrics[:2000]
    assert worked_example.server.rest("GET", "/v1/maps/etna/stats")[1]["per_robot"] == {"rover-a": 2}
