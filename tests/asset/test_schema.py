"""The lightStage USD schema: generated files up to date, and what a plain USD process sees.

The registry side runs in fresh Python processes whose only help is
``PXR_PLUGINPATH_NAME=<repo>/plugins/lightStage`` (no lightstage import), as usdview or any
DCC would see the plugin; expectations come from parsing ``schemas/schema.usda`` here.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCHEMA = REPO / "schemas" / "schema.usda"
PLUGIN = REPO / "plugins" / "lightStage"


def run_python(code: str, env_extra: dict | None = None, plugin: bool = True) -> str:
    """Run ``code`` in a fresh interpreter with a minimal environment; returns stdout."""
    env = {"PATH": os.environ.get("PATH", ""), "HOME": os.environ.get("HOME", "/tmp")}
    if plugin:
        env["PXR_PLUGINPATH_NAME"] = str(PLUGIN)
    env.update(env_extra or {})
    proc = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def schema_classes() -> dict:
    """Class -> {property: (default, full doc)} parsed from schema.usda with Sdf."""
    from pxr import Sdf
    layer = Sdf.Layer.OpenAsAnonymous(str(SCHEMA))
    out = {}
    for prim in layer.rootPrims:
        if prim.name == "GLOBAL":
            continue
        props = {}
        for prop in prim.properties:
            default = prop.default if hasattr(prop, "default") else None
            props[prop.name] = (default, prop.documentation)
        out[prim.name] = {"doc": prim.documentation, "props": props,
                          "customData": dict(prim.customData)}
    return out


def squash(text: str) -> str:
    return " ".join(text.split())


def test_generated_files_are_up_to_date():
    proc = subprocess.run([sys.executable, "-m", "lightstage_tools.genschema", "--check"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_check_reports_a_stale_file(tmp_path):
    from lightstage_tools import genschema
    fresh = tmp_path / "fresh"
    genschema.generate(fresh)
    assert genschema.differences(fresh, PLUGIN) == ""
    stale = tmp_path / "stale"
    stale.mkdir()
    for name in genschema.GENERATED:
        (stale / name).write_text((PLUGIN / name).read_text())
    text = (stale / "generatedSchema.usda").read_text()
    (stale / "generatedSchema.usda").write_text(text.replace("= 1.4", "= 1.5"))
    diff = genschema.differences(fresh, stale)
    assert "-    uniform float lightStage:eta = 1.5" in diff
    assert "+    uniform float lightStage:eta = 1.4" in diff


def test_plug_info_is_a_codeless_plugin_with_real_paths():
    text = (PLUGIN / "plugInfo.json").read_text()
    assert "@PLUG_INFO" not in text
    body = json.loads("".join(l for l in text.splitlines(True) if not l.lstrip().startswith("#")))
    (plugin,) = body["Plugins"]
    assert plugin["Name"] == "lightStage"
    assert plugin["LibraryPath"] == ""
    assert plugin["ResourcePath"] == "."
    assert plugin["Root"] == "."
    assert plugin["Type"] == "resource"
    assert set(plugin["Info"]["Types"]) == {"LightStageReflectanceField",
                                            "LightStageFieldLayer",
                                            "LightStageFieldBindingAPI"}
    # the copy shipped inside the package is the same
    shipped = REPO / "lib" / "lightstage" / "plugin" / "lightStage"
    for name in ("plugInfo.json", "generatedSchema.usda"):
        assert (shipped / name).read_text() == (PLUGIN / name).read_text()


REGISTRY_DUMP = """
    import json
    from pxr import Usd, Tf
    r = Usd.SchemaRegistry()
    out = {}
    for name, find in (("LightStageReflectanceField", r.FindConcretePrimDefinition),
                       ("LightStageFieldLayer", r.FindConcretePrimDefinition),
                       ("LightStageFieldBindingAPI", r.FindAppliedAPIPrimDefinition)):
        d = find(name)
        if d is None:
            out[name] = None
            continue
        props = {}
        for p in d.GetPropertyNames():
            a = d.GetAttributeDefinition(p)
            fallback = a.GetFallbackValue() if a else None
            if fallback is not None and not isinstance(fallback, (int, float, str)):
                fallback = list(fallback)
            props[p] = {"doc": d.GetPropertyDocumentation(p), "fallback": fallback,
                        "type": str(a.GetTypeName()) if a else "rel",
                        "uniform": str(d.GetPropertyDefinition(p).GetVariability())}
        t = r.GetTypeFromName(name)
        out[name] = {"doc": d.GetDocumentation(), "props": props,
                     "kind": str(r.GetSchemaKind(t)), "type": t.typeName}
    out["canOnlyApplyTo"] = list(
        Usd.SchemaRegistry.GetAPISchemaCanOnlyApplyToTypeNames("LightStageFieldBindingAPI", ""))
    out["methodTokens"] = [str(x) for x in r.FindConcretePrimDefinition(
        "LightStageReflectanceField").GetPropertyMetadata(
        "lightStage:compression:method", "allowedTokens") or []]
    s = Usd.Stage.CreateInMemory()
    f = s.DefinePrim("/f", "LightStageReflectanceField")
    out["stageFallbackEta"] = f.GetAttribute("lightStage:eta").Get()
    out["isTyped"] = f.IsA(Usd.Typed)
    from pxr import UsdGeom
    m = UsdGeom.Mesh.Define(s, "/m").GetPrim()
    x = s.DefinePrim("/x", "Xform")
    out["meshCanApply"] = bool(m.CanApplyAPI("LightStageFieldBindingAPI"))
    out["xformCanApply"] = bool(x.CanApplyAPI("LightStageFieldBindingAPI"))
    m.ApplyAPI("LightStageFieldBindingAPI")
    out["uvPrimvarFallback"] = m.GetAttribute("lightStage:uvPrimvar").Get()
    print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def registry() -> dict:
    return json.loads(run_python(REGISTRY_DUMP))


def test_a_plain_usd_process_sees_the_types(registry):
    field = registry["LightStageReflectanceField"]
    api = registry["LightStageFieldBindingAPI"]
    assert field is not None and api is not None
    assert field["kind"] == "ConcreteTyped"
    assert api["kind"] == "SingleApplyAPI"
    assert registry["isTyped"]
    assert registry["canOnlyApplyTo"] == ["Mesh"]
    assert registry["meshCanApply"] and not registry["xformCanApply"]
    assert registry["methodTokens"] == ["none", "pca", "dct"]
    assert registry["stageFallbackEta"] == pytest.approx(1.4)
    assert registry["uvPrimvarFallback"] == "st"


def test_the_registry_holds_every_property_with_fallback_and_doc(registry):
    expected = schema_classes()
    assert set(expected) == {"LightStageReflectanceField", "LightStageFieldLayer",
                             "LightStageFieldBindingAPI"}
    for name, cls in expected.items():
        got = registry[name]
        assert squash(cls["doc"]), f"{name} has no doc string in schema.usda"
        assert got["doc"] and squash(cls["doc"]).startswith(squash(got["doc"]).rstrip("."))
        assert set(got["props"]) == set(cls["props"])
        for prop, (default, doc) in cls["props"].items():
            assert prop.startswith("lightStage:"), f"{prop} is not namespaced"
            assert squash(doc), f"{name}.{prop} has no doc string"
            brief = squash(got["props"][prop]["doc"])
            # the registry keeps the first sentence of the doc
            assert brief and squash(doc).startswith(brief.rstrip(".")), (prop, brief)
            assert re.match(r".*[\w)'\"]\.?$", brief)
            fallback = got["props"][prop]["fallback"]
            if default is None:
                assert fallback is None or fallback == [] or fallback == "", (prop, fallback)
            elif isinstance(default, float):
                assert fallback == pytest.approx(default)
            elif isinstance(default, (int, str)):
                assert fallback == default
            else:
                assert fallback == pytest.approx(list(default))
    props = registry["LightStageReflectanceField"]["props"]
    assert props["lightStage:eta"]["fallback"] == pytest.approx(1.4)
    assert props["lightStage:basis:grid"]["fallback"] == [0, 0]
    assert props["lightStage:compression:method"]["fallback"] == "none"
    assert props["lightStage:maps:normal"]["type"] == "asset"
    assert props["lightStage:basis:directions"]["type"] == "vector3f[]"
    api = registry["LightStageFieldBindingAPI"]["props"]
    assert api["lightStage:field"]["type"] == "rel"
    assert api["lightStage:uvPrimvar"]["fallback"] == "st"


def test_the_token_table_is_the_schema():
    # every lightStage name the code uses comes from lightstage.asset.names.Tokens: it must
    # hold exactly the properties schema.usda declares, each under its derived Python name
    from lightstage.asset import names
    declared = {prop for cls in schema_classes().values() for prop in cls["props"]}
    tokens = names.Tokens.all()
    assert set(tokens.values()) == declared
    for key, value in tokens.items():
        parts = value.split(":")[1:]
        assert key == parts[0] + "".join(p[0].upper() + p[1:] for p in parts[1:]), value
    for role in [*names.FILES.values(), *names.LAYER_FILES.values()]:
        assert role.attribute in declared
    # and no other module of the package spells one in a string literal of its own
    for path in (REPO / "lib" / "lightstage").rglob("*.py"):
        if path.name != "names.py":
            spelled = re.findall(r"[\"']lightStage:[A-Za-z0-9:]+[\"']", path.read_text())
            assert not spelled, f"{path.relative_to(REPO)} spells {spelled}: use names.Tokens"


def test_without_the_plugin_path_the_types_are_unknown():
    # the negative control: the variable, not something else, makes USD see the schema
    out = run_python("""
        from pxr import Usd
        print(Usd.SchemaRegistry().FindConcretePrimDefinition("LightStageReflectanceField"))
    """, plugin=False)
    assert out.strip() == "None"


def test_importing_the_asset_package_registers_the_plugin_even_after_pxr():
    out = run_python("""
        from pxr import Usd, UsdGeom, Sdf          # pxr first: plugins already scanned
        import os
        import lightstage.asset.names
        from lightstage.asset import plugin_path
        print(Usd.SchemaRegistry().FindConcretePrimDefinition(
            "LightStageReflectanceField") is not None)
        print(str(plugin_path.plugin_dir()) in os.environ["PXR_PLUGINPATH_NAME"])
        # child processes inherit the variable and see the schema on their own
        import subprocess, sys
        print(subprocess.run([sys.executable, "-c",
            "from pxr import Usd; print(Usd.SchemaRegistry().FindApplied"
            "APIPrimDefinition('LightStageFieldBindingAPI') is not None)"],
            capture_output=True, text=True).stdout.strip())
    """, plugin=False)
    assert out.split() == ["True", "True", "True"]


def test_a_schema_registry_built_too_early_is_reported():
    out = run_python("""
        from pxr import Usd, UsdGeom
        stage = Usd.Stage.CreateInMemory()
        UsdGeom.Mesh.Define(stage, "/m")            # builds USD's schema registry
        from lightstage.asset import plugin_path
        from lightstage.core.errors import AssetError
        try:
            plugin_path.require()
        except AssetError as e:
            print("refused:", e)
    """, plugin=False)
    assert out.startswith("refused:") and "PXR_PLUGINPATH_NAME" in out
