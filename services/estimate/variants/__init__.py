"""The variants of the estimation core: one module each, declaring one :class:`~..base.Variant`
named ``VARIANT`` (see docs/filters.md). Every module here is a variant; adding a module adds
one."""
