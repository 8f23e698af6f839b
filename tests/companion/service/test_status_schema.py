"""The one status model (issue 21): every key the page's script reads is in the model.

``companion/service/status_model.py`` is the status's only definition; its schema (every key
path :func:`~companion.service.status_model.to_json` can write, with its type) is generated
from the dataclasses. Here ``statuspage.js`` is read as the browser would (a small tokenizer,
block scopes, ``const``/``let``/``for ... of``/destructuring/arrow parameters) and every chain
of property reads that starts from the status object is checked against that schema: a key
the script reads and the model does not have fails this test, naming the key and its line.

And the model itself: one serialiser for the file and the page, keys left out or written as
the status always wrote them, the systemd line from the same model.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass

import pytest

from companion.service.status_model import (
    EngineChoice,
    EngineStatus,
    LatencyStatus,
    LoggingStatus,
    PageOff,
    ServiceStatus,
    SourceStatus,
    StartingStatus,
    View,
    WriterCounts,
    schema,
    status_line,
    to_json,
)

from support import ROOT

SCRIPT = ROOT / "companion" / "service" / "static" / "statuspage.js"
#: The script's names for a whole status snapshot: a function parameter ``s``, the ``last``
#: snapshot kept between renders.
ROOTS = frozenset({"s", "last"})

# ---------------------------------------------------------------------------------------------
# A JavaScript reader, enough for the page's script


@dataclass(frozen=True)
class Tok:
    kind: str  # "id", "num", "str", "punct"
    text: str
    line: int


_PUNCT = (
    "...", "===", "!==", "**=", "=>", "?.", "??", "||", "&&", "==", "!=", "<=", ">=", "+=",
    "-=", "*=", "/=", "++", "--",
)  # fmt: skip
_WORD = re.compile(r"[A-Za-z_$][\w$]*")
_NUM = re.compile(r"\d[\d.eE_xXa-fA-F]*|\.\d+")


def tokenize(src: str) -> list[Tok]:
    """Identifiers, numbers, string literals (the text parts of a template literal too: its
    ``${...}`` parts are code) and punctuation; comments dropped. No regex literals (the
    page's script has none)."""
    out: list[Tok] = []
    i, line, n = 0, 1, len(src)
    stack: list[int] = []  # for each open ${ of a template: the brace depth it opened at
    depth = 0
    while i < n:
        c = src[i]
        if c == "\n":
            line += 1
            i += 1
        elif c.isspace():
            i += 1
        elif src.startswith("//", i):
            i = src.find("\n", i)
            i = n if i < 0 else i
        elif src.startswith("/*", i):
            j = src.index("*/", i)
            line += src.count("\n", i, j)
            i = j + 2
        elif c in "'\"":
            j = i + 1
            while src[j] != c:
                j += 2 if src[j] == "\\" else 1
            out.append(Tok("str", src[i + 1 : j], line))
            i = j + 1
        elif c == "`" or (c == "}" and stack and stack[-1] == depth):
            if c == "}":  # the end of a ${...}: back into the template's text
                stack.pop()
                out.append(Tok("punct", ")", line))
            j = i + 1
            while src[j] != "`" and not src.startswith("${", j):
                j += 2 if src[j] == "\\" else 1
            line += src.count("\n", i, j)
            out.append(Tok("str", src[i + 1 : j], line))
            if src[j] == "`":
                i = j + 1
            else:
                stack.append(depth)
                out.append(Tok("punct", "(", line))  # ${ x } reads as ( x )
                i = j + 2
                continue
        elif m := _WORD.match(src, i):
            out.append(Tok("id", m.group(), line))
            i = m.end()
        elif m := _NUM.match(src, i):
            out.append(Tok("num", m.group(), line))
            i = m.end()
        else:
            p = next((p for p in _PUNCT if src.startswith(p, i)), c)
            if p == "{":
                depth += 1
            elif p == "}":
                depth -= 1
            out.append(Tok("punct", p, line))
            i += len(p)
    return out


#: Methods of arrays (and strings) whose result is the same list: the chain goes on.
_SAME_LIST = frozenset({"slice", "reverse", "filter", "concat", "sort"})
#: Methods that call their function with each item: its parameter is an item.
_PER_ITEM = frozenset({"map", "filter", "some", "every", "forEach", "find", "findIndex"})
_DECL = frozenset({"const", "let", "var"})

Path_ = tuple[str, ...]


@dataclass(frozen=True)
class Read:
    path: Path_
    line: int

    @property
    def text(self) -> str:
        return render(self.path)


def render(path: Path_) -> str:
    out = ""
    for seg in path:
        out += seg if seg.startswith("[") else f".{seg}"
    return out.lstrip(".")


class Reader:
    """Walks the tokens once, with a scope per ``{ }``; a name is bound to a status path, to a
    set of constant strings (``for (const k of ["a", "b"])``), or to nothing (shadowing)."""

    def __init__(self, toks: list[Tok]) -> None:
        self.t = toks
        self.scopes: list[dict[str, object]] = [{}]
        self.pending: dict[str, object] = {}  # a function's parameters, for its next block
        self.arrow_params: dict[int, object] = {}  # token index of a parameter -> binding
        self.ends: dict[int, int] = {}  # token index -> scopes that end there
        self.after_group: dict[int, Path_] = {}  # (a.b || []).map(...): the chain after ")"
        self.reads: list[Read] = []

    # -- names ---------------------------------------------------------------------------
    def lookup(self, name: str) -> object:
        for scope in reversed(self.scopes):
            if name in scope:
                return scope[name]
        return () if name in ROOTS else None

    def bind(self, name: str, value: object) -> None:
        self.scopes[-1][name] = value

    def tok(self, i: int) -> Tok:
        return self.t[i] if i < len(self.t) else Tok("punct", ";", -1)

    def is_(self, i: int, text: str) -> bool:
        return self.tok(i).text == text and self.tok(i).kind in ("punct", "id")

    def close(self, i: int) -> int:
        """The index after the bracket group opening at ``i``."""
        pairs = {"(": ")", "[": "]", "{": "}"}
        want = [pairs[self.t[i].text]]
        i += 1
        while want:
            t = self.tok(i)
            if t.kind == "punct" and t.text in pairs:
                want.append(pairs[t.text])
            elif t.kind == "punct" and t.text == want[-1]:
                want.pop()
            i += 1
        return i

    # -- chains ------------------------------------------------------------------------
    def chain(self, i: int, path: Path_, record: bool) -> tuple[object, int]:
        """Read ``.key``, ``?.key``, ``[...]`` and method calls after a status value at
        ``i``; returns (the value: a path or None, the index after the chain)."""
        value: object = path
        while isinstance(value, tuple):
            p: Path_ = value
            if self.is_(i, ".") or self.is_(i, "?."):
                name = self.tok(i + 1).text
                if self.is_(i + 2, "("):  # a method
                    if name in _PER_ITEM:
                        self._item_param(i + 3, (*p, "[]"))
                    if record and p:
                        self.reads.append(Read(p, self.tok(i).line))
                    if name in _SAME_LIST:
                        i = self.close(i + 2)
                        continue
                    return None, i + 2
                if name == "length":
                    if record and p:
                        self.reads.append(Read(p, self.tok(i).line))
                    return None, i + 2
                value, i = (*p, name), i + 2
            elif self.is_(i, "["):
                inner = self.tok(i + 1)
                if self.is_(i + 2, "]") and inner.kind == "str":
                    value, i = (*p, inner.text), i + 3
                elif self.is_(i + 2, "]") and inner.kind == "num":
                    value, i = (*p, f"[{int(inner.text)}]"), i + 3
                elif self.is_(i + 2, "]") and inner.kind == "id":
                    keys = self.lookup(inner.text)
                    if isinstance(keys, frozenset):  # each constant key is read
                        for k in sorted(keys):
                            if record:
                                self.reads.append(Read((*p, k), inner.line))
                        return None, i + 3
                    value, i = (*p, "*"), i + 3
                else:
                    break
            else:
                break
        if record and isinstance(value, tuple) and value:
            self.reads.append(Read(value, self.tok(i - 1).line))
        return value, i

    def _item_param(self, i: int, item: Path_) -> None:
        """``(x) =>`` or ``x =>`` at ``i``: ``x`` is bound to ``item`` in that function."""
        if self.is_(i, "(") and self.tok(i + 1).kind == "id" and self.is_(i + 2, ")"):
            self.arrow_params[i + 1] = item
        elif self.tok(i).kind == "id" and self.is_(i + 1, "=>"):
            self.arrow_params[i] = item

    def value(self, i: int) -> object:
        """What the expression at ``i`` is worth, without recording reads: a status path
        when it is one (``a.b || {}``, ``a && a.b``, ``(a.b || []).slice()``), else None."""
        if self.is_(i, "("):
            inner = self.value(i + 1)
            j = self.close(i)
            if isinstance(inner, tuple):
                v, j = self.chain(j, inner, record=False)
            else:
                v = None
        elif self.tok(i).kind == "id" and not self.is_(i - 1, "."):
            base = self.lookup(self.tok(i).text)
            if not isinstance(base, tuple):
                return None
            v, j = self.chain(i + 1, base, record=False)
        else:
            return None
        if self.is_(j, "&&"):
            return self.value(j + 1)
        if self.is_(j, "||") or self.is_(j, "??") or self.tok(j).text in (";", ",", ")", "]"):
            return v
        return None

    # -- the walk ----------------------------------------------------------------------
    def run(self) -> list[Read]:
        i = 0
        while i < len(self.t):
            i = self.step(i)
        return self.reads

    def push_until(self, end: int, names: dict[str, object]) -> None:
        """A scope with ``names`` from now until token ``end``."""
        self.scopes.append(names)
        self.ends[end] = self.ends.get(end, 0) + 1

    def expr_end(self, j: int) -> int:
        """Where the expression at ``j`` ends (a comma, a closing bracket, a semicolon)."""
        while j < len(self.t):
            if self.tok(j).kind == "punct" and self.tok(j).text in "([{":
                j = self.close(j)
            elif self.tok(j).kind == "punct" and self.tok(j).text in ",)]};":
                return j
            else:
                j += 1
        return j

    def arrow(self, params: list[tuple[str, int]], arrow_at: int) -> int:
        """Parameters of an arrow function whose ``=>`` is at ``arrow_at``: bound in its
        body (a block, or the expression that follows)."""
        names = {name: self.arrow_params.get(k) for name, k in params}
        if self.is_(arrow_at + 1, "{"):
            self.pending = names
        else:
            self.push_until(self.expr_end(arrow_at + 1), names)
        return arrow_at + 1

    def step(self, i: int) -> int:
        for _ in range(self.ends.pop(i, 0)):
            self.scopes.pop()
        t = self.t[i]
        if i in self.after_group:
            _, j = self.chain(i, self.after_group.pop(i), record=True)
            if j > i:
                return j
        if t.kind == "punct" and t.text == "(":
            inner = self.value(i + 1)
            end = self.close(i)
            if isinstance(inner, tuple) and (self.is_(end, ".") or self.is_(end, "[")):
                self.after_group[end] = inner
            return i + 1
        if t.kind == "punct" and t.text == "{":
            self.scopes.append(dict(self.pending))
            self.pending = {}
            return i + 1
        if t.kind == "punct" and t.text == "}":
            if len(self.scopes) > 1:
                self.scopes.pop()
            return i + 1
        if t.kind != "id":
            return i + 1
        if t.text == "function":
            j = i + 1 if self.is_(i + 1, "(") else i + 2
            params = self._names(j + 1, self.close(j) - 1)
            self.pending = {p: (() if p in ROOTS else None) for p in params}
            return self.close(j)
        if t.text in _DECL:
            return self._declaration(i + 1)
        if t.text == "for" and self.is_(i + 1, "(") and self.tok(i + 2).text in _DECL:
            head_end = self.close(i + 1)  # the loop's names last for its body
            body_end = self.close(head_end) if self.is_(head_end, "{") else self.expr_end(head_end)
            self.push_until(body_end, {})
            return self._for_of(i + 3)
        if self.is_(i + 1, "=>"):  # x => ...
            return self.arrow([(t.text, i)], i + 1)
        if self.is_(i - 1, "(") and self._arrow_after(i):  # (a, b) => ...
            end = self.close(i - 1)
            params = [(self.t[k].text, k) for k in range(i, end - 1) if self.t[k].kind == "id"]
            return self.arrow(params, end)
        if self.is_(i - 1, ".") or self.is_(i - 1, "?.") or self._object_key(i):
            return i + 1
        base = self.lookup(t.text)
        if isinstance(base, tuple):
            _, j = self.chain(i + 1, base, record=True)
            return max(j, i + 1)
        return i + 1

    def _arrow_after(self, i: int) -> bool:
        end = self.close(i - 1)
        return self.is_(end, "=>") and all(
            self.t[k].kind == "id" or self.is_(k, ",") for k in range(i, end - 1)
        )

    def _object_key(self, i: int) -> bool:
        return self.is_(i + 1, ":") and (self.is_(i - 1, "{") or self.is_(i - 1, ","))

    def _names(self, a: int, b: int) -> list[str]:
        return [self.t[k].text for k in range(a, b) if self.t[k].kind == "id"]

    def _object_pattern(self, i: int, source: object) -> int:
        """``{ a, b: c, d = 1 }`` at ``i`` taken from ``source``: each key is read from it and
        its local name bound to that path; returns the index after the pattern."""
        end = self.close(i)
        k = i + 1
        while k < end - 1:
            key = self.tok(k)
            if key.kind not in ("id", "str"):
                k += 1
                continue
            path = (*source, key.text) if isinstance(source, tuple) else None
            if path is not None:
                self.reads.append(Read(path, key.line))
            local, k = key.text, k + 1
            if self.is_(k, ":") and self.tok(k + 1).kind == "id":
                local, k = self.tok(k + 1).text, k + 2
            elif self.is_(k, ":"):  # a nested pattern: its names are not followed
                k = self.close(k + 1) if self.tok(k + 1).text in "{[" else k + 2
                local = ""
            if local:
                self.bind(local, path)
            depth = 0
            while k < end - 1 and not (depth == 0 and self.is_(k, ",")):  # skip a default
                depth += self.tok(k).text in "([{"
                depth -= self.tok(k).text in ")]}"
                k += 1
            k += 1
        return end

    def _declaration(self, i: int) -> int:
        if self.is_(i, "{"):  # const { a, b: c } = x: each key is read from x
            end = self.close(i)
            source = self.value(end + 1) if self.is_(end, "=") else None
            return self._object_pattern(i, source)
        if self.is_(i, "["):  # const [a, b] = x: each name is an item of x
            end = self.close(i)
            source = self.value(end + 1) if self.is_(end, "=") else None
            for n, k in enumerate(k for k in range(i + 1, end - 1) if self.t[k].kind == "id"):
                self.bind(
                    self.t[k].text, (*source, f"[{n}]") if isinstance(source, tuple) else None
                )
            return end
        if self.tok(i).kind != "id":
            return i
        name = self.tok(i).text
        self.bind(name, self.value(i + 2) if self.is_(i + 1, "=") else None)
        return i + 1

    def _for_of(self, i: int) -> int:
        """``for (const X of E)``, ``for (const [k, v] of Object.entries(E))``."""
        if self.is_(i, "["):
            end = self.close(i)
            names = self._names(i + 1, end - 1)
            source: object = None
            if (
                self.is_(end, "of")
                and self.tok(end + 1).text == "Object"
                and self.tok(end + 3).text == "entries"
            ):
                source = self.value(end + 5)
            for n, name in enumerate(names):
                item = (*source, "*") if n == 1 and isinstance(source, tuple) else None
                self.bind(name, item)
            return end
        name = self.tok(i).text
        if not self.is_(i + 1, "of"):
            self.bind(name, None)
            return i + 1
        if self.is_(i + 2, "["):  # a list of constant strings
            end = self.close(i + 2)
            items = self.t[i + 3 : end - 1]
            if all(t.kind == "str" or t.text == "," for t in items):
                self.bind(name, frozenset(t.text for t in items if t.kind == "str"))
                return end
        source = self.value(i + 2)
        self.bind(name, (*source, "[]") if isinstance(source, tuple) else None)
        return i + 2


def script_reads(src: str) -> list[Read]:
    """Every status key path ``src`` reads, with its line."""
    return Reader(tokenize(src)).run()


def missing(reads: list[Read], known: dict[str, str]) -> list[str]:
    """The reads whose path the schema does not have, as ``line N: path``."""
    return [f"line {r.line}: {r.text}" for r in reads if not in_schema(r.path, known)]


def in_schema(path: Path_, known: dict[str, str]) -> bool:
    """Whether the schema has ``path``: a key matches itself or a mapping's ``*``, an index
    ``[i]`` a tuple's ``[i]`` or a list's ``[]``; below a ``json`` node (an open mapping)
    anything goes."""
    at = ""
    for seg in path:
        if "json" in known.get(at, "").split("|"):
            return True
        if seg.startswith("["):
            options = [f"{at}{seg}", f"{at}[]"]
        else:
            options = [f"{at}.{seg}".lstrip("."), f"{at}.*".lstrip(".")]
        at = next((o for o in options if o in known), "")
        if not at:
            return False
    return True


# ---------------------------------------------------------------------------------------------
# The page's script against the model


def test_every_key_the_page_reads_is_in_the_model() -> None:
    reads = script_reads(SCRIPT.read_text(encoding="utf-8"))
    paths = {r.text for r in reads}
    # The reader sees the script: the panels' keys, nested, per source, per item.
    for seen in (
        "starting",
        "engine.output.pending_m",
        "mavlink.recent.skipped",
        "mavlink.ekf_flags",
        "sources.*.clock.jitter_ms",
        "sources.*.clock.out_of_order",  # c[k], k from a constant list
        "sources.*.rate_hz",
        "transports.*.reopens",
        "vehicle.dvl.velocity_body_mps[0]",
        "vehicle.autopilot.latitude_deg",
        "fixes[][5]",
        "track[][2]",
        "messages[].severity",
        "headline.reasons",
        "status_page.interval_s",
        "updated_utc",
    ):
        assert seen in paths, (seen, sorted(paths))
    assert len(paths) >= 80, sorted(paths)
    assert missing(reads, schema()) == []


def test_a_key_the_model_does_not_have_fails() -> None:
    """The check can fail: a misspelt key, a key of the wrong section, a tuple index past its
    end, an item key of a list of lists, a constant key (``c[k]``) the model lacks."""
    known = schema()
    src = """
      function drawX(s) {
        const m = s.mavlink || {};
        const ok = m.link_up;
        const bad = m.link_upp;
        for (const [name, src] of Object.entries(s.sources || {})) {
          const c = src.clock || {};
          for (const k of ["dropped", "dropped_twice"]) if (c[k]) ok(k);
        }
        for (const f of s.fixes || []) use(f[6], `${s.engine.sigma}`);
        const [t, n] = (s.track || [])[0] || [];
        return s.now && s.now.heading;
      }
    """
    destructured = """
      function drawY(s) {
        const { link_up, link_upp: gone, recent = {} } = s.mavlink || {};
        const { nothing } = s;
        return [link_up, gone, recent.skipped, nothing];
      }
    """
    wrong = missing(script_reads(destructured), known)
    assert {w.split(": ", 1)[1] for w in wrong} == {"mavlink.link_upp", "nothing"}
    assert {"line 3: mavlink.link_upp", "line 4: nothing"} <= set(wrong)
    assert missing(script_reads(src), known) == [
        "line 5: mavlink.link_upp",
        "line 8: sources.*.clock.dropped_twice",
        "line 10: fixes[][6]",
        "line 10: engine.sigma",
        "line 12: now.heading",
    ]
    broken = SCRIPT.read_text(encoding="utf-8").replace("m.link_up ?", "m.link_is_up ?")
    assert broken != SCRIPT.read_text(encoding="utf-8")
    assert [m.split(": ", 1)[1] for m in missing(script_reads(broken), known)] == [
        "mavlink.link_is_up"
    ]


def test_shadowed_names_are_not_the_status() -> None:
    src = """
      function el(tag, attrs) { const e = make(tag); e.textContent = "x"; return e.nothing; }
      function drawEngine(s) {
        const e = s.engine || {};
        const x = (e) => e.width;           // a parameter shadows
        return [e.state, x, pts.map((p) => p.height), (s.track || []).map((p) => p[1])];
      }
    """
    assert {r.text for r in script_reads(src)} == {"engine", "engine.state", "track", "track[][1]"}


# ---------------------------------------------------------------------------------------------
# The model: one serialiser, keys as they always were


def _engine() -> EngineStatus:
    return EngineStatus(
        state="ok",
        estimator="fusion",
        model="dnn",
        ins_rate_hz=20.0,
        rate_error=None,
        dvl_hold_s=0.5,
        choice=None,
        alpha=0.5,
        beta=0.25,
        steps=10,
        lost_steps=0,
        fixes={"usbl_accepted": 2},
        north_m=1.0,
        east_m=2.0,
        sigma_m=0.5,
        overrides=(),
        output=None,
    )


def _sources() -> dict[str, SourceStatus]:
    return {"ins": SourceStatus("ok", 0.01, 100, 1, 0.01, {"checksum": 1}, rate_hz=20.0)}


def test_sections_the_service_lacks_are_left_out_and_page_keys_stay_on_the_page() -> None:
    st = ServiceStatus(_sources(), _engine(), 3, pid=42, status_interval_s=1.0)
    file = to_json(st)
    assert set(file) == {"sources", "engine", "solutions", "pid", "status_interval_s"}
    assert file["sources"]["ins"] == {
        "state": "ok",
        "age_s": 0.01,
        "decoded": 100,
        "rejected": 1,
        "recent_reject_share": 0.01,
        "rejected_by_reason": {"checksum": 1},
    }
    assert "engine" not in file["engine"]  # no engine choice known: none of its keys
    page = to_json(st, View.PAGE)
    assert "pid" not in page and "status_interval_s" not in page
    assert page["origin"] is None and page["track"] == [] and page["headline"] is None
    assert page["sources"]["ins"]["rate_hz"] == 20.0 and page["sources"]["ins"]["clock"] is None
    assert "received_texts" not in page and "received_texts" not in file


def test_flattened_parts_and_json_names() -> None:
    choice = EngineChoice("fusion-dnn-20hz", True, None, "adaptive", "adaptive")
    eng = to_json(dataclasses.replace(_engine(), choice=choice))
    assert eng["engine"] == "fusion-dnn-20hz" and eng["calibration"] is None
    assert "choice" not in eng
    lat = LatencyStatus.of([0.001, 0.002, 0.003], [1.0, 9.5, 10.0], 10.0, 1.0)
    assert to_json(lat) == {
        "n": 3,
        "p50": 2.0,
        "p99": 3.0,
        "max": 3.0,
        "recent": {"s": 1.0, "n": 2, "p50": 3.0, "p99": 3.0, "max": 3.0},
    }
    assert LatencyStatus.of([], [], 0.0, 1.0) is None
    logging = LoggingStatus("/logs", "ok", None, False, WriterCounts({"ins": 3}, {}, {}, 0, None))
    assert to_json(logging) == {
        "dir": "/logs",
        "state": "ok",
        "reason": None,
        "paused": False,
        "written": {"ins": 3},
        "dropped_records": {},
        "dropped_bytes": {},
        "failures": 0,
        "first_error": None,
    }
    assert to_json(StartingStatus()) == {"starting": True}
    assert to_json(PageOff()) == {"enabled": False}


def test_stopped_is_written_only_when_true_and_the_systemd_line() -> None:
    st = ServiceStatus(_sources(), _engine(), 3)
    assert "stopped" not in to_json(st)
    log = LoggingStatus(None, "off", None, False)
    done = ServiceStatus(_sources(), _engine(), 3, stopped=True, logging=log)
    assert to_json(done)["stopped"] is True
    assert status_line(done) == "ins=ok engine=ok sigma=0.5m logging=off"


def test_schema_lists_page_and_file_keys_with_types() -> None:
    page, file = schema(), schema(ServiceStatus, View.FILE)
    assert page["mavlink.latency_ms.*.p95"] == "float"
    assert page["fixes[][4]"] == "float|null"
    assert page["transports.*.queue"] == "null|object" and page["transports.*.queue.*"] == "json"
    assert page["starting"] == "bool" and "status_file" not in page
    assert file["status_file.written"] == "int"
    assert "vehicle" not in file and "sources.*.clock" not in file


@pytest.mark.parametrize("root", [ServiceStatus, StartingStatus])
def test_every_model_class_has_a_rule(root: type) -> None:
    assert all(isinstance(v, str) and v for v in schema(root).values())
