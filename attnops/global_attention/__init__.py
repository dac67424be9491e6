"""global_attention operator family (being built)."""

__all__: list[str] = []
