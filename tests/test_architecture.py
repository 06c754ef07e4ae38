"""The package's architecture, read from its source: the import graph (no cycles, no upstream
package importing a downstream one) and one definition of each shared piece of maths.

The graph is built with ``ast`` from every module's imports, at module level and inside
functions, absolute and relative: an import inside a function that only hides a cycle from the
interpreter is still an edge here.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

from lightstage.analysis import kernels, lobe, separation, shadow
from lightstage.capture import matte_region
from lightstage.core import brdf, brdf_jit, colour, frame, sphere
from lightstage.relight import matte
from lightstage.render import shading, usdlights
from lightstage.simulate import interreflection, optics, truth
from lightstage.texture import compress, tangents

ROOT = Path(__file__).resolve().parents[1]
LIB = ROOT / "lib"
#: package roots: the library, and the two that sit on top of it
ROOTS = {"lightstage": LIB, "lightstage_tools": ROOT / "tools",
         "lightstage_pipeline": ROOT / "pipeline"}

#: the library's stage packages, upstream first: a package imports only from its own rank or
#: below
ORDER = ["core", "capture", "field", "relight", "analysis", "texture", "asset", "render"]
#: packages outside the chain: what each may import (besides itself)
SIMULATE_MAY_IMPORT = {"core", "capture"}
PLAN_MAY_NOT_IMPORT = {"render", "simulate"}


def module_files() -> dict[str, Path]:
    """Every module of the three package roots, by dotted name."""
    out = {}
    for top, base in ROOTS.items():
        for path in sorted((base / top).rglob("*.py")):
            parts = path.relative_to(base).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


MODULES = module_files()


def _is_package(name: str) -> bool:
    return MODULES.get(name, Path()).name == "__init__.py"


def imports_of(name: str, path: Path) -> list[tuple[str, int]]:
    """``(imported module, line)`` for every import in the module (any depth in its body),
    restricted to the three package roots. ``from X import Y`` names module ``X.Y`` when that
    is a module, else ``X``; relative imports resolve against the module's package."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if _is_package(name) else name.rpartition(".")[0]
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            targets = [f"{source}.{a.name}" if f"{source}.{a.name}" in MODULES else source
                       for a in node.names]
        else:
            continue
        for target in targets:
            if target.split(".")[0] not in ROOTS:
                continue
            # `import a.b.c` binds a, but loads a.b.c: the edge is to the deepest module
            while target not in MODULES and "." in target:
                target = target.rpartition(".")[0]
            out.append((target, node.lineno))
    return out


def import_graph() -> dict[str, dict[str, int]]:
    """``graph[a][b] = line``: module ``a`` imports module ``b`` (first such line)."""
    graph: dict[str, dict[str, int]] = {}
    for name, path in MODULES.items():
        edges = graph.setdefault(name, {})
        for target, line in imports_of(name, path):
            if target != name:
                edges.setdefault(target, line)
    return graph


GRAPH = import_graph()


def where(a: str, b: str) -> str:
    return f"{MODULES[a].relative_to(ROOT)}:{GRAPH[a][b]}: {a} -> {b}"


def stage(name: str) -> str | None:
    """The stage package of a library module (``lightstage.core.sphere`` -> ``core``), None
    for the package root."""
    parts = name.split(".")
    return parts[1] if parts[0] == "lightstage" and len(parts) > 1 else None


def strongly_connected(graph) -> list[list[str]]:
    """Tarjan's strongly connected components with more than one module (the cycles)."""
    index, low, on_stack, stack, out = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def cycle_edges(component: list[str]) -> list[str]:
    members = set(component)
    return [where(a, b) for a in component for b in GRAPH[a] if b in members]


# --- (a) the import graph ----------------------------------------------------------------------

def test_the_graph_sees_every_kind_of_import(tmp_path):
    # module level, absolute: analysis.functions imports the analysis kernels
    assert "lightstage.analysis.kernels" in GRAPH["lightstage.analysis.functions"]
    # `from lightstage.core import X` is an edge to the module X, not to the package
    assert "lightstage.core.brdf_jit" in GRAPH["lightstage.core.brdf"]
    # an import inside a function is an edge too (the simulate command's clothing colours)
    assert "lightstage.relight.clothing" in GRAPH["lightstage_tools.simulate_cmd"]
    # relative imports resolve against the module's package, at any depth of the body
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from .sphere import normalize\n"
                     "    import lightstage.core.basis\n    from . import camera\n")
    found = {t for t, _ in imports_of("lightstage.core._probe", probe)}
    assert found == {"lightstage.core.sphere", "lightstage.core.basis", "lightstage.core.camera"}


def test_no_import_cycles():
    cycles = strongly_connected(GRAPH)
    assert not cycles, "import cycles:\n" + "\n".join(
        "  cycle " + " <-> ".join(c) + "\n    " + "\n    ".join(cycle_edges(c)) for c in cycles)


def _allowed(a: str, b: str) -> bool:
    top_a, top_b = a.split(".")[0], b.split(".")[0]
    if top_a != "lightstage":
        return True                                  # the tools and the pipeline sit on top
    if top_b != "lightstage":
        return False                                 # the library never imports them
    sa, sb = stage(a), stage(b)
    if sb is None or sa == sb:
        return True                                  # the package root; within a package
    if sa is None:
        return False                                 # the root imports no stage
    if sa == "simulate":
        return sb in SIMULATE_MAY_IMPORT
    if sa == "plan":
        return sb not in PLAN_MAY_NOT_IMPORT
    if sb in ("simulate", "plan"):
        return False                                 # nothing in the chain depends on them
    if sa not in ORDER or sb not in ORDER:
        return False                                 # a new package: give it its place
    return ORDER.index(sb) <= ORDER.index(sa)


def test_no_upstream_package_imports_a_downstream_one():
    bad = [where(a, b) for a in sorted(GRAPH) for b in sorted(GRAPH[a]) if not _allowed(a, b)]
    assert not bad, ("imports against the data's direction (" + " < ".join(ORDER)
                     + "; simulate imports core and capture only; plan anything but render):\n  "
                     + "\n  ".join(bad))


def test_every_stage_package_has_its_place():
    stages = {stage(m) for m in MODULES if stage(m)}
    assert stages <= set(ORDER) | {"simulate", "plan"}, stages - set(ORDER)


def test_the_order_rule_catches_an_upstream_import():
    assert not _allowed("lightstage.core.sphere", "lightstage.field.store")
    assert not _allowed("lightstage.texture.bake", "lightstage.asset.names")
    assert not _allowed("lightstage.simulate.stage", "lightstage.field.store")
    assert not _allowed("lightstage.render.renderer", "lightstage.plan")
    assert not _allowed("lightstage.asset.write", "lightstage_tools.cli")
    assert _allowed("lightstage.render.renderer", "lightstage.asset.names")
    assert _allowed("lightstage_tools.cli", "lightstage.simulate.stage")
    assert strongly_connected({"a": {"b": 1}, "b": {"c": 1}, "c": {"a": 1}, "d": {"a": 1}}) \
        == [["a", "b", "c"]]


# --- (b) one definition of each shared piece ---------------------------------------------------

#: where each shared piece lives: the only modules that may define it
HOMES = {
    "fresnel": {"lightstage/core/brdf_jit.py", "lightstage/core/brdf.py"},
    "beckmann": {"lightstage/core/brdf_jit.py", "lightstage/core/brdf.py"},
    "v-groove G": {"lightstage/core/brdf_jit.py", "lightstage/core/brdf.py"},
    "frame from a normal": {"lightstage/core/frame.py"},
    "shadow-bit packer": {"lightstage/texture/compress.py"},
    "luminance weights": {"lightstage/core/colour.py"},
}
#: a definition's name that says it is one of the pieces
NAMES = {
    "fresnel": re.compile(r"fresnel", re.I),
    "beckmann": re.compile(r"beckmann", re.I),
    "v-groove G": re.compile(r"v_?groove", re.I),
    "frame from a normal": re.compile(r"frame_from|orthonormal_basis|^tangent_frame$|basis_from",
                                      re.I),
    "shadow-bit packer": re.compile(r"pack_(shadow_)?bits", re.I),
    "luminance weights": re.compile(r"^(luminance|LUMINANCE|LUMA)$"),
}
#: the formulas' tell-tales in the source
FORMULAS = {
    "fresnel": re.compile(r"eta\s*\*\s*eta\s*-\s*1|\(g\s*-\s*c\)\s*/\s*\(g\s*\+\s*c\)"
                          r"|rs\s*\*\s*rs\s*\+\s*rp\s*\*\s*rp"),
    "beckmann": re.compile(r"exp\(\s*-\s*tan2?\s*/\s*m"),
    "v-groove G": re.compile(r"2(\.0)?\s*\*\s*n_?(dot_)?h\w*\s*/"),
    "frame from a normal": re.compile(r"<\s*0\.9\s*,?\s*\[?\[?1\.0|np\.cross\(\s*(helper|np\.where)"
                                      r"|copysign\(\s*1\.0\s*,\s*n"),
    "shadow-bit packer": re.compile(r"np\.packbits\([^)]*bitorder"),
    "luminance weights": re.compile(r"0\.2126"),
}


def library_sources() -> dict[str, str]:
    return {str(p.relative_to(LIB)): p.read_text() for p in sorted((LIB / "lightstage").rglob(
        "*.py"))}


def test_each_shared_piece_is_defined_in_its_home_only():
    bad = []
    for rel, text in library_sources().items():
        tree = ast.parse(text)
        defined = [(n.name, n.lineno) for n in ast.walk(tree)
                   if isinstance(n, (ast.FunctionDef, ast.ClassDef))]
        defined += [(t.id, n.lineno) for n in tree.body if isinstance(n, ast.Assign)
                    for t in n.targets if isinstance(t, ast.Name)]       # module constants
        for name, lineno in defined:
            for piece, pattern in NAMES.items():
                if pattern.search(name) and rel not in HOMES[piece]:
                    bad.append(f"{rel}:{lineno}: {name} ({piece})")
        for lineno, line in enumerate(text.splitlines(), 1):
            code = line.split("#")[0]
            for piece, pattern in FORMULAS.items():
                if pattern.search(code) and rel not in HOMES[piece]:
                    bad.append(f"{rel}:{lineno}: the {piece} formula: {line.strip()}")
    assert not bad, "second definitions (call the one in its home instead):\n  " + "\n  ".join(bad)


def test_the_formula_patterns_find_the_homes():
    sources = library_sources()
    for piece, pattern in FORMULAS.items():
        homes = [rel for rel in HOMES[piece] if pattern.search(sources[rel])]
        assert homes, f"the {piece} pattern no longer finds its own definition"


def test_the_numpy_terms_are_the_compiled_ones():
    """``brdf``'s array forms are ufuncs of ``brdf_jit``'s functions, not a formula of their own:
    each body is one call to the term of the same name."""
    tree = ast.parse((LIB / "lightstage/core/brdf.py").read_text())
    terms = {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)
             and n.name in ("fresnel", "vgroove_g", "beckmann")}
    assert set(terms) == {"fresnel", "vgroove_g", "beckmann"}
    for name, node in terms.items():
        body = [s for s in node.body if not (isinstance(s, ast.Expr)
                                             and isinstance(s.value, ast.Constant))]
        assert len(body) == 1 and isinstance(body[0], ast.Return), name
        call = body[0].value
        assert ast.unparse(call.func) == f"brdf_jit.{name}", name
        assert isinstance(getattr(brdf, name), type(brdf.fresnel)), name   # a numba ufunc


@pytest.mark.parametrize("user, name, home", [
    (kernels, "fresnel", brdf_jit), (kernels, "vgroove_g", brdf_jit),
    (kernels, "beckmann", brdf_jit), (shading, "fresnel", brdf_jit),
    (shading, "vgroove_g", brdf_jit), (kernels, "frame_from_z_scalar", frame),
    (lobe, "frame_from_z", frame), (sphere, "frame_from_z", frame),
    (usdlights, "frame_from_z", frame), (interreflection, "frame_from_z", frame),
    (truth, "frame_from_z", frame), (tangents, "frame_from_z", frame),
    (optics, "brdf", brdf),
    (kernels, "LUMINANCE", colour), (shadow, "masked_quantile", separation),
    (optics, "MatteRegion", matte_region), (matte, "MatteRegion", matte_region),
])
def test_users_call_the_one_definition(user, name, home):
    assert getattr(user, name) is (home if name == "brdf" else getattr(home, name))
    assert not hasattr(shadow, "LUMINANCE") and not hasattr(shadow, "luminance")


def test_the_asset_uses_the_one_shadow_bit_packer():
    from lightstage.asset import texel_field
    asset_modules = [texel_field]
    try:
        from lightstage.asset import names
        asset_modules.append(names)
    except ImportError:
        pass
    users = [m for m in asset_modules if hasattr(m, "pack_shadow_bits")
             or hasattr(m, "unpack_shadow_bits")]
    assert users
    for m in users:
        for fn in ("pack_shadow_bits", "unpack_shadow_bits"):
            if hasattr(m, fn):
                assert getattr(m, fn) is getattr(compress, fn), f"{m.__name__}.{fn}"


REUSED = ("tangent_frames", "noise_sigma", "specular_coefficient", "open_asset")


def test_a_name_means_one_thing():
    """Names that once meant two things: each is defined at most once in the library."""
    seen: dict[str, list[str]] = {}
    for rel, text in library_sources().items():
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and node.name in REUSED:
                seen.setdefault(node.name, []).append(f"{rel}:{node.lineno}")
    twice = {k: v for k, v in seen.items() if len(v) > 1}
    assert not twice, twice
