"""derbench's feeder data as the package ``derbench.feeders`` (this folder, mapped into the
package by pyproject.toml's ``[tool.setuptools.package-dir]``): DSS files, manifests and
profiles, read through ``importlib.resources`` by :func:`derbench.grid.manifest.feeders_dir`
(``$DERBENCH_FEEDERS`` overrides it). See README.md here for the files' provenance."""
