"""The fleet job: many vehicles, each identified from its pooled trips, one Dask task per vehicle.

Data flow: inputs (manifest or folder) -> one task per vehicle on Dask distributed (`engine`), which
runs the protocol of `training` and writes the vehicle's run folder exactly as `phvehicle fit` does
(`task`), plus its per-trip table (`trips`, `payload`) -> the fleet tables, outliers, figures and
fleet.md (`tables`, `outliers`, `figures`, `markdown`), orchestrated by `run`.
"""
