"""The `apc` subcommands: each composes the layers below and may import anything."""
