"""The YAML spec (format v1, docs/spec.md): user files into a checked `Spec`. The loader, the
units of its numbers, the targets it names and the plant matrices it reads."""
