"""Tree -> equivalent smaller tree. Pure, idempotent, never changes what a query matches.

Rewrites: nested ``Seq``/``Alt``/``And``/``Or`` flattened; one-element ``Seq``/``Alt`` and
``Repeat{1,1}`` unwrapped; duplicate alternatives dropped (the first one wins, as in
matching); ``NOT NOT x`` -> ``x``; a ``Set`` of one plain value -> that value. A pattern node
that needs none of them is kept as it is (not copied).
"""
from __future__ import annotations

from index.query import ast


def simplify(node: object) -> object:
    """Simplify a ``Query``, a composite node or a pattern node."""
    if isinstance(node, ast.Query):
        return ast.Query(simplify(node.expr), node.within)
    if isinstance(node, ast.Atom):
        return ast.Atom(node.key, _pattern(node.pattern), node.edits)
    if isinstance(node, ast.Not):
        inner = simplify(node.arg)
        return inner.arg if isinstance(inner, ast.Not) else ast.Not(inner)
    if isinstance(node, (ast.And, ast.Or)):
        kind = type(node)
        args: list = []
        for a in node.args:
            a = simplify(a)
            args.extend(a.args if isinstance(a, kind) else (a,))
        return args[0] if len(args) == 1 else kind(tuple(args))
    return _pattern(node)


def _pattern(p: object) -> object:
    """The simplified ``p``; ``p`` itself (no copy) when nothing in it changes, as in the
    patterns most queries are (a new node per node was a tenth of a short query's compile)."""
    t = type(p)
    if t in _LEAVES:
        return p
    if t is ast.Repeat:
        item = p.item
        if type(item) not in _LEAVES:
            item = _pattern(item)
        if p.min == 1 and p.max == 1:
            return item
        return p if item is p.item else ast.Repeat(item, p.min, p.max)
    if t is ast.Seq:
        items: list = []
        changed = False
        for it in p.items:
            ti = type(it)
            if ti in _LEAVES or (ti is ast.Repeat and type(it.item) in _LEAVES and (it.min != 1 or it.max != 1)):
                items.append(it)  # a value or a run of one: kept (``_pattern`` without the call)
                continue
            new = _pattern(it)
            if type(new) is ast.Seq:
                items.extend(new.items)
                changed = True
            else:
                items.append(new)
                changed |= new is not it
        if len(items) == 1:
            return items[0]
        return ast.Seq(tuple(items)) if changed else p
    if t is ast.Alt:
        opts: list = []
        for o in p.options:
            o = _pattern(o)
            for x in o.options if type(o) is ast.Alt else (o,):
                if x not in opts:
                    opts.append(x)
        if len(opts) == 1:
            return opts[0]
        if len(opts) == len(p.options) and all(a is b for a, b in zip(opts, p.options)):
            return p
        return ast.Alt(tuple(opts))
    if t is ast.Tagged:
        item = _pattern(p.item)
        return p if item is p.item else ast.Tagged(item, p.label, p.at)
    if t is ast.Set and not p.negated and len(p.items) == 1 and type(p.items[0]) is ast.Value:
        return p.items[0]
    return p


#: nodes that simplify never changes (a ``Set`` may become its one value)
_LEAVES = frozenset((ast.Value, ast.Range, ast.Tolerance, ast.Any))
