"""Editing (paper sections 5 and 7): op math, soft selection, the edit stack in USD, and baking.

Layer 4: may import :mod:`subedit.usd`, :mod:`subedit.io`, :mod:`subedit.model` and :mod:`subedit.errors`.

* :mod:`~subedit.edit.ops` -- what each op does to a material (adjust, paint, paste, filter), one module per op
* :mod:`~subedit.edit.registry` -- each op's schema type registered with the function that applies its prim
* :mod:`~subedit.edit.params` -- an op prim's parameters: authored values, else the schema's fallbacks
* :mod:`~subedit.edit.selection` -- soft selection by scribbles (AppProp, Nystrom)
* :mod:`~subedit.edit.stack` -- the composed ``subedit:edits`` stack: ops added, disabled, removed in layers
* :mod:`~subedit.edit.bake` -- stacks evaluated into textures, with a content-addressed cache
"""
