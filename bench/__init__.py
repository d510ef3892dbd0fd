"""Checkout tools that measure the server: the serving benchmark (`bench.serving`) and the soak
(`bench.soak`). Run from the repository root (`python -m bench.soak ...`); they use the installed
`policystop` package and, for the soak's fixture bundles, the end-to-end tests' fixture maker."""
