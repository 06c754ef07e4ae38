"""asset: the published USD asset, the field in texture space with its analysis (section 4.5).

Modules: ``names`` (the schema's names, the asset's files and their encodings: one table),
``plugin_path`` (the lightStage schema plugin), ``layout`` (where the files go, versions),
``write`` and ``read`` (the asset's two directions), ``validate`` (USD's rules and the schema's),
``texel_field`` (the asset's field decoded and relit in texture space), ``relight_kernel`` (a
compressed component relit from its 8-bit codes, numba), ``publish`` (a field baked,
compressed and written).

Rules: every property is named through ``names.Tokens`` and declared in ``schemas/schema.usda``;
the root layer references only its own version's files; an asset that cannot be published,
opened or validated raises :class:`~lightstage.core.errors.AssetError`. Imports everything
upstream but render.
"""
