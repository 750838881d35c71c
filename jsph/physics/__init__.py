"""The physics: the Model / State types and reference data (`model`, `reference`), the SPH sums,
the material laws and equation of state, boundaries, contact and adhesion (`contact/`), outcomes,
and the term and material registries (`terms`). Imports `core` and `native` only."""
