"""The commands that make the project's own files, apart from the library: the Rust
tests' fixtures (`fixtures`, `image_fixtures`), the variants table (`variants`), and
the checks of a served model against PyTorch's predictions (`servecheck`,
`served_accuracy`). Each runs as `python -m effloc.tools.<name>` or its console script.
"""
