"""User parts: a CAD mesh becomes a part class (``twin parts add``) and is checked in the cell (``twin parts check``).

The catalog that lists every class, shipped and user, is twin.scene.catalog; the generator of the six shipped
parts is twin.scene.partgen.
"""
