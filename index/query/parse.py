"""Query text -> tree (``index.query.ast``). See docs/query-language.md for the grammar.

A hand-written tokenizer and recursive-descent parser; every error is a
``QuerySyntaxError`` with the character position and a caret line. Limits on the size of a
query are enforced here (before any work is done) and again in ``validate``.
"""
from __future__ import annotations

import re
from typing import NamedTuple

from index.api import _maker
from index.query import ast
from index.query.errors import QueryLimitError, QuerySyntaxError
from index.query.simplify import simplify

MAX_QUERY_CHARS = 20_000
MAX_DEPTH = 32  # nesting of parentheses, composite or pattern

KEYWORDS = {"AND", "OR", "NOT", "WITHIN"}
_IDENT = re.compile(r"[A-Za-z][A-Za-z0-9_.\-]*|_[A-Za-z0-9][A-Za-z0-9_.\-]*")
_NUMBER = re.compile(r"(\d+(?:\.\d+)?)(ms|s)?(?![A-Za-z0-9_])")
_SPACE = re.compile(r"(?:\s+|#[^\n]*)+")
_PUNCT = ("..", "(", ")", "[", "]", "{", "}", ",", "|", "+", "*", "?", "~", ":", "^", "_", "$")
_PUNCT1 = frozenset(p for p in _PUNCT if len(p) == 1)  # ".." is the one longer token


class Token(NamedTuple):
    """One token (immutable; a tuple because a query makes dozens and a frozen dataclass
    takes several times as long to make)."""

    kind: str  # KEY NAME NUM KW PUNCT AT AT_KF AT_LABEL EOF
    text: str
    pos: int
    unit: str | None = None  # for NUM: "s", "ms" or None


def tokenize(text: str) -> list[Token]:
    """Split ``text`` into tokens; ``#`` starts a comment (except in ``@#N``)."""
    if len(text) > MAX_QUERY_CHARS:
        raise QueryLimitError(f"query is {len(text)} characters long; the limit is {MAX_QUERY_CHARS}")
    out: list[Token] = []
    i, n = 0, len(text)
    while True:
        m = _SPACE.match(text, i)
        if m:
            i = m.end()
        if i >= n:
            out.append(Token("EOF", "", n))
            return out
        c = text[i]
        if c == "@":
            if text.startswith("@#", i):
                out.append(Token("AT_KF", "@#", i))
                i += 2
            elif text.startswith("@$", i):
                out.append(Token("AT_LABEL", "@$", i))
                i += 2
            else:
                out.append(Token("AT", "@", i))
                i += 1
            continue
        m = _NUMBER.match(text, i)
        if m:
            out.append(Token("NUM", m.group(1), i, m.group(2)))
            i = m.end()
            continue
        m = _IDENT.match(text, i)
        if m:
            word = m.group(0)
            j = _SPACE.match(text, m.end())
            after = j.end() if j else m.end()
            if word in KEYWORDS:
                out.append(Token("KW", word, i))
            elif after < n and text[after] == ":" and not text.startswith("::", after):
                out.append(Token("KEY", word, i))
            else:
                out.append(Token("NAME", word, i))
            i = m.end()
            continue
        p = ".." if text.startswith("..", i) else c if c in _PUNCT1 else None
        if p is not None:
            out.append(Token("PUNCT", p, i))
            i += len(p)
        else:
            if c.isdigit():  # e.g. 1e9 or 2x: the number pattern refused what follows the digits
                word = re.match(r"[0-9A-Za-z_.]+", text[i:]).group(0)
                raise QuerySyntaxError(f"malformed number {word!r}: write whole numbers (3), decimals "
                                       "(0.5) or times (0.5s, 500ms)", text, i)
            if c == "-":
                raise QuerySyntaxError("unexpected '-': values, tolerances, times and edit counts "
                                       "are never negative", text, i)
            raise QuerySyntaxError(f"unexpected character {c!r}", text, i)


class _Parser:
    def __init__(self, text: str):
        self.text = text
        self.toks = tokenize(text)
        self.i = 0
        self.tok: Token = self.toks[0]  # the current token, ``toks[i]`` (an attribute: read very often)
        self.depth = 0

    # -- helpers
    def peek(self, k: int = 1) -> Token:
        return self.toks[min(self.i + k, len(self.toks) - 1)]

    def is_(self, kind: str, text: str | None = None, tok: Token | None = None) -> bool:
        t = tok or self.tok
        return t.kind == kind and (text is None or t.text == text)

    def take(self) -> Token:
        t = self.tok
        self.i += 1
        if self.i < len(self.toks):  # (past EOF only on the way to an error)
            self.tok = self.toks[self.i]
        return t

    def expect(self, kind: str, text: str | None, what: str) -> Token:
        if not self.is_(kind, text):
            self.fail(f"expected {what}, found {self.describe(self.tok)}")
        return self.take()

    def fail(self, message: str, tok: Token | None = None):
        raise QuerySyntaxError(message, self.text, (tok or self.tok).pos)

    @staticmethod
    def describe(t: Token) -> str:
        if t.kind == "EOF":
            return "the end of the query"
        if t.kind == "KEY":
            return f"the key {t.text!r}"
        return repr(t.text + (t.unit or ""))

    def enter(self):
        self.depth += 1
        if self.depth > MAX_DEPTH:
            raise QueryLimitError(f"query nests parentheses deeper than {MAX_DEPTH} levels")

    def leave(self):
        self.depth -= 1

    def close(self, opening: Token) -> None:
        """Take the ')' matching ``opening``; point at ``opening`` if the query ends first."""
        if self.is_("PUNCT", ")"):
            self.take()
        elif self.is_("EOF"):
            self.fail("'(' is never closed: the query ends before its ')'", opening)
        else:
            self.fail(f"expected ')' to close the '(' at column {opening.pos + 1}, found {self.describe(self.tok)}")

    def int_(self, what: str) -> int:
        t = self.tok
        if t.kind != "NUM" or "." in t.text or t.unit:
            self.fail(f"expected {what} (a whole number), found {self.describe(t)}")
        self.take()
        return int(t.text)

    # -- composite layer
    def query(self) -> ast.Query:
        if self.is_("EOF"):
            self.fail("empty query: expected an atomic query such as 'support: BF+'")
        expr = self.or_()
        within = None
        if self.is_("KW", "WITHIN"):
            self.take()
            within = self.seconds("a time such as 0.5s after WITHIN")
        if not self.is_("EOF"):
            t = self.tok
            if t.kind == "KEY":
                self.fail("expected AND or OR before the next atomic query")
            if self.is_("PUNCT", ")"):
                self.fail("unbalanced ')'")
            self.fail(f"unexpected {self.describe(t)}")
        return ast.Query(expr, within)

    def seconds(self, what: str) -> float:
        t = self.tok
        if t.kind != "NUM" or t.unit is None:
            self.fail(f"expected {what}")
        self.take()
        v = float(t.text)
        return v / 1000.0 if t.unit == "ms" else v

    def or_(self):
        args = [self.and_()]
        while self.is_("KW", "OR"):
            self.take()
            args.append(self.and_())
        return args[0] if len(args) == 1 else ast.Or(tuple(args))

    def and_(self):
        args = [self.unary()]
        while self.is_("KW", "AND"):
            self.take()
            args.append(self.unary())
        return args[0] if len(args) == 1 else ast.And(tuple(args))

    def unary(self):
        t = self.tok
        if self.is_("KW", "NOT"):
            self.take()
            return ast.Not(self.unary())
        if self.is_("PUNCT", "("):
            self.take()
            self.enter()
            e = self.or_()
            self.leave()
            self.close(t)
            return e
        if t.kind == "KEY":
            return self.atom()
        if t.kind == "NAME":
            self.fail(f"expected a key name followed by ':' (as in 'support: BF+'), found {t.text!r}")
        self.fail(f"expected an atomic query 'KEY: PATTERN', found {self.describe(t)}")

    def atom(self) -> ast.Atom:
        key = self.take()
        self.expect("PUNCT", ":", "':' after the key name")
        if self._pattern_ends():
            self.fail(f"empty pattern for key {key.text!r}")
        pattern = self.alt()
        edits = 0
        if self.is_("PUNCT", "~"):
            self.take()
            edits = self.int_("the number of edits after '~'")
        if not self._pattern_ends():
            t = self.tok
            if t.kind == "KEY":
                self.fail("expected AND or OR before the next atomic query")
            self.fail(f"unexpected {self.describe(t)} in the pattern")
        return ast.Atom(key.text, pattern, edits)

    def _pattern_ends(self) -> bool:
        t = self.tok
        return t.kind in ("EOF", "KW", "KEY") or (t.kind == "PUNCT" and t.text in (")", "~"))

    # -- pattern layer
    def alt(self):
        opts = [self.seq()]
        while self.is_("PUNCT", "|"):
            self.take()
            opts.append(self.seq())
        return opts[0] if len(opts) == 1 else ast.Alt(tuple(opts))

    def seq(self):
        items = []
        while not (self._pattern_ends() or self.is_("PUNCT", "|")):
            items.append(self.postfix())
        if not items:
            self.fail(f"expected a value, '_', '[', or '(' here, found {self.describe(self.tok)}")
        return items[0] if len(items) == 1 else ast.Seq(tuple(items))

    def postfix(self):
        node = self.primary()
        while self.is_("PUNCT") and self.tok.text in "+*?{":
            t = self.take()
            if t.text == "+":
                node = ast.Repeat(node, 1, None)
            elif t.text == "*":
                node = ast.Repeat(node, 0, None)
            elif t.text == "?":
                node = ast.Repeat(node, 0, 1)
            else:
                lo = self.int_("a repetition count after '{'")
                hi: int | None = lo
                if self.is_("PUNCT", ","):
                    self.take()
                    hi = None if self.is_("PUNCT", "}") else self.int_("an upper bound after ','")
                self.expect("PUNCT", "}", "'}' to close the repetition")
                if hi is not None and hi < lo:
                    self.fail(f"repetition {{{lo},{hi}}}: the upper bound is below the lower", t)
                node = ast.Repeat(node, lo, hi)
        label, at = None, []
        while self.tok.kind in ("AT", "AT_KF", "AT_LABEL") or self.is_("PUNCT", "$"):
            t = self.take()
            if t.kind == "AT":
                at.append(ast.AtTime(self.seconds("a time such as 0.5s after '@'")))
            elif t.kind == "AT_KF":
                at.append(ast.AtKeyframe(self.int_("a keyframe index after '@#'")))
            elif t.kind == "AT_LABEL":
                at.append(ast.AtLabel(self.expect("NAME", None, "a label name after '@$'").text))
            else:
                if label is not None:
                    self.fail("an element has at most one label", t)
                label = self.expect("NAME", None, "a label name after '$'").text
        if label is not None or at:
            node = ast.Tagged(node, label, tuple(at))
        return node

    def primary(self):
        t = self.tok
        if self.is_("PUNCT", "("):
            # (k~eps) is a tolerance; anything else is a group
            if self.peek().kind == "NUM" and self.is_("PUNCT", "~", self.peek(2)):
                self.take()
                center = self.int_("a value")
                self.take()
                eps = self.int_("a tolerance after '~'")
                self.expect("PUNCT", ")", "')' to close the tolerance")
                return ast.Tolerance(center, eps)
            self.take()
            self.enter()
            if self.is_("PUNCT", ")"):
                self.fail("empty group '()'")
            if self.is_("EOF"):
                self.fail("'(' is never closed: the query ends here", t)
            inner = self.alt()
            self.leave()
            self.close(t)
            return inner
        if self.is_("PUNCT", "["):
            self.take()
            negated = False
            if self.is_("PUNCT", "^"):
                self.take()
                negated = True
            items = []
            while not self.is_("PUNCT", "]"):
                if self.is_("EOF"):
                    self.fail("'[' is never closed: the query ends before its ']'", t)
                items.append(self.set_item())
                if self.is_("PUNCT", ","):
                    self.take()
            self.take()
            if not items:
                self.fail("empty value set '[]'", t)
            return ast.Set(tuple(items), negated)
        if self.is_("PUNCT", "_"):
            self.take()
            return ast.Any()
        if t.kind in ("NUM", "NAME"):
            return self.set_item()
        self.fail(f"expected a value, '_', '[', or '(' here, found {self.describe(t)}")

    def set_item(self):
        t = self.tok
        if t.kind == "NAME":
            self.take()
            return ast.Value(t.text)
        if self.is_("PUNCT", "(") and self.peek().kind == "NUM" and self.is_("PUNCT", "~", self.peek(2)):
            return self.primary()
        v = self.int_("a value")
        if self.is_("PUNCT", ".."):
            self.take()
            hi = self.int_("the end of the range after '..'")
            if hi < v:
                self.fail(f"range {v}..{hi} is empty", t)
            return ast.Range(v, hi)
        return ast.Value(v)


#: the commonest queries, atoms ``KEY: e1 e2 ...`` (each maybe in parentheses) joined by
#: AND or by OR, maybe ``WITHIN t``, each element a value (a name or a whole number), a
#: tolerance ``(c~e)`` or ``_``, maybe with one of ``+ * ?``, maybe followed by tags (``$a``,
#: ``@$a``, ``@#3``, ``@0.5s``): read by ``_plain_query`` from one ``findall`` and no recursive
#: descent (the general parser was half of a short query's compile). Anything else, errors
#: included, goes through the parser. Every token ends where the tokenizer would end it; the
#: last alternative takes any other character, so the tokens cover the text (but trailing
#: white space) and a text that is not plain shows one.
_WORD = r"(?!(?:AND|OR|NOT|WITHIN)(?![A-Za-z0-9_.\-]))[A-Za-z][A-Za-z0-9_.\-]*"  # an identifier, not a keyword
_ENDS = r"(?=[\s()]|\Z)"
_FAST_TOKEN = re.compile(
    rf"\s*(?:({_WORD})\s*:(?!:)"  # a key (first: a name followed by ':' is one)
    rf"|((?:({_WORD})|(\d+)|\(\s*(\d+)\s*~\s*(\d+)\s*\)|(_)(?![A-Za-z0-9]))([+*?]?)){_ENDS}"  # an element
    rf"|(\$|@\$)({_WORD}){_ENDS}|@\#(\d+){_ENDS}|@(\d+(?:\.\d+)?)(ms|s){_ENDS}"  # tags
    rf"|(AND|OR)(?=[\s(])|WITHIN\s+(\d+(?:\.\d+)?)(ms|s){_ENDS}"
    rf"|(\()|(\))|(\S))")
_QUANT = {"+": (1, None), "*": (0, None), "?": (0, 1)}

# the plain query's nodes made with every field given (``index.api._maker``: the instance's
# ``__dict__`` filled directly instead of a frozen ``__setattr__`` per field); the same nodes,
# equal and hashing alike (tests/test_compile_fast.py)
_value, _tolerance, _repeat, _any = (_maker(c) for c in (ast.Value, ast.Tolerance, ast.Repeat, ast.Any))
_seq, _tagged, _atom, _query = (_maker(c) for c in (ast.Seq, ast.Tagged, ast.Atom, ast.Query))
_and, _or = _maker(ast.And), _maker(ast.Or)


def _plain_query(text: str) -> ast.Query | None:
    """The tree of ``text`` when it is a plain query (see ``_FAST_TOKEN``), the same as the
    parser's (tests/test_compile_fast.py holds the two equal on random texts); None otherwise.
    Equal elements of the query share one node (nodes are values; ``validate`` and
    ``compile`` key what they learn of a node by atom)."""
    atoms: list = []
    key = None  # the current atom's key, its items, the last item's tags
    items: list = []
    label, at = None, []
    within = None
    join = None  # "AND" or "OR": the one the query joins its atoms with
    need_atom = True  # at the start and after a join an atom (maybe in parentheses) comes next; None after WITHIN
    paren = False  # inside the parentheses around an atom
    nodes: dict = {}  # element token -> its node

    def close_atom():
        if label is not None or at:
            items[-1] = _tagged(items[-1], label, tuple(at))
        atoms.append(_atom(key, items[0] if len(items) == 1 else _seq(tuple(items)), 0))

    for (kname, el, name, num, center, eps, gap, quant, sigil, lname, kf, t, tunit, conj, w, wunit,
         opening, closing, other) in _FAST_TOKEN.findall(text):
        if el:  # an element
            if key is None:
                return None
            if label is not None or at:
                items[-1] = _tagged(items[-1], label, tuple(at))
                label, at = None, []
            node = nodes.get(el)
            if node is None:
                node = (_value(name) if name else _value(int(num)) if num else _any() if gap
                        else _tolerance(int(center), int(eps)))
                if quant:
                    node = _repeat(node, *_QUANT[quant])
                nodes[el] = node
            items.append(node)
        elif sigil or kf or t:  # a tag of the last element
            if key is None or not items:
                return None
            if sigil == "$":
                if label is not None:
                    return None  # the parser's error: at most one label
                label = lname
            elif sigil:
                at.append(ast.AtLabel(lname))
            elif kf:
                at.append(ast.AtKeyframe(int(kf)))
            else:
                v = float(t)
                at.append(ast.AtTime(v / 1000.0 if tunit == "ms" else v))
        elif kname:
            if not need_atom:
                return None  # two atoms without a join between them, or one after WITHIN
            key, items, need_atom = kname, [], False
        elif conj or w or closing:  # the atom so far is complete (a join inside parentheses: the parser's)
            if need_atom is not False or paren != bool(closing):
                return None  # no atom before it, after WITHIN, or a join inside parentheses
            if key is not None:  # (else the atom was closed by its ')')
                if not items:
                    return None
                close_atom()
                key, label, at = None, None, []
            if closing:
                paren = False
            elif w:
                v = float(w)
                within, need_atom = (v / 1000.0 if wunit == "ms" else v), None
            else:
                if join is not None and conj != join:
                    return None  # AND and OR together: the parser's precedence
                join, need_atom = conj, True
        elif opening:
            if not need_atom or paren:
                return None  # a group in a pattern, or parentheses in parentheses
            paren = True
        else:
            return None  # ``other``: not a plain query
    if need_atom or paren:
        return None
    if key is not None:
        if not items:
            return None
        close_atom()
    expr = atoms[0] if len(atoms) == 1 else _and(tuple(atoms)) if join == "AND" else _or(tuple(atoms))
    return _query(expr, within)


def parse(text: str) -> ast.Query:
    """Parse query text into an ``ast.Query``. Raises ``QuerySyntaxError`` (with a caret line)
    or ``QueryLimitError``."""
    if not isinstance(text, str):
        raise QuerySyntaxError(f"a query must be text, got {type(text).__name__}", "", 0)
    if len(text) <= MAX_QUERY_CHARS:  # (longer texts: the parser, which refuses them)
        tree = _plain_query(text)
        if tree is not None:
            return tree
    return _Parser(text).query()


def parse_simplified(text: str) -> ast.Query:
    """``simplify(parse(text))``. A plain query's tree (``_plain_query``) is simplified as it
    is read (no nested sequences, sets, alternatives or ``{1}``; tests/test_compile_fast.py
    checks), so it skips the rewrite's walk."""
    if isinstance(text, str) and len(text) <= MAX_QUERY_CHARS:
        tree = _plain_query(text)
        if tree is not None:
            return tree
    return simplify(parse(text))
