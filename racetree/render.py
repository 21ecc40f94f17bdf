"""Pictures of a tree: py_trees' own ASCII and DOT, and an SVG drawn here without Graphviz.

The SVG uses a simple tidy layout (leaves on a row in order, parents centred over their children),
which is all a behaviour tree needs and saves users installing Graphviz for one picture.
"""

from __future__ import annotations

from html import escape

import py_trees

_FILL = {"Sequence": "#f4a261", "Selector": "#8ecae6", "Parallel": "#cdb4db"}
_W, _H, _GAP_X, _GAP_Y = 150, 38, 16, 56


def ascii_tree(root: py_trees.behaviour.Behaviour) -> str:
    return py_trees.display.ascii_tree(root)


def dot_tree(root: py_trees.behaviour.Behaviour) -> str:
    return py_trees.display.dot_tree(root).to_string()


def _children(node: py_trees.behaviour.Behaviour) -> list:
    kids = list(node.children)
    guard = getattr(node, "condition_tree", None)
    return ([guard] if guard is not None else []) + kids


def svg_tree(root: py_trees.behaviour.Behaviour, title: str = "") -> str:
    positions: dict[int, tuple[float, float]] = {}
    next_x = [0.0]

    def place(node, depth: int) -> float:
        kids = _children(node)
        if not kids:
            x = next_x[0]
            next_x[0] += _W + _GAP_X
        else:
            xs = [place(k, depth + 1) for k in kids]
            x = (xs[0] + xs[-1]) / 2
        positions[id(node)] = (x, depth * (_H + _GAP_Y))
        return x

    place(root, 0)
    width = max(x for x, _ in positions.values()) + _W + 20
    height = max(y for _, y in positions.values()) + _H + 50
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
             f'font-family="sans-serif" font-size="12">',
             f'<text x="10" y="20" font-size="14" font-weight="bold">{escape(title)}</text>']

    def draw(node) -> None:
        x, y = positions[id(node)]
        y += 30
        for kid in _children(node):
            kx, ky = positions[id(kid)]
            dashed = ' stroke-dasharray="4,3"' if kid is getattr(node, "condition_tree", None) else ""
            parts.append(f'<line x1="{x + _W / 2 + 10:.0f}" y1="{y + _H:.0f}" x2="{kx + _W / 2 + 10:.0f}" '
                         f'y2="{ky + 30:.0f}" stroke="#555"{dashed}/>')
            draw(kid)
        kind = type(node).__name__
        fill = _FILL.get(kind, "#e9ecef" if node.children else "#d8f3dc")
        parts.append(f'<g><title>{escape(kind)}</title><rect x="{x + 10:.0f}" y="{y:.0f}" width="{_W}" height="{_H}" '
                     f'rx="6" fill="{fill}" stroke="#333"/>')
        parts.append(f'<text x="{x + 10 + _W / 2:.0f}" y="{y + 16:.0f}" text-anchor="middle">{escape(node.name[:24])}</text>')
        parts.append(f'<text x="{x + 10 + _W / 2:.0f}" y="{y + 30:.0f}" text-anchor="middle" fill="#555" '
                     f'font-size="10">{escape(kind)}</text></g>')

    draw(root)
    parts.append("</svg>")
    return "\n".join(parts)
