"""Application layer: CLI, scene schema and loader, renderer, viewer, exporter, bench."""
