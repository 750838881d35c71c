"""Scenes: the built-in scene files (*.toml), their loader and validator (`scene`), the builder
registry and `Simulation` (`build`), and each builder beside its scene (`impact`, `two_mass`,
`testscenes`; they register when `jsph/__init__.py` imports them)."""
