"""early_fusion operator family (being built)."""

__all__: list[str] = []
