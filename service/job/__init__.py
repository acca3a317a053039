"""patchflow.service.job: one job, from its spec to its store. `spec` is the frozen, validated
job description and `plan` the pure plan computed once from the spec and the scene (views per
stage, sources, fusion, partitions); `importer`, `steps`, `fusion_step` and `mesh_step` are the
steps that read the plan and write the store, `masks` the per-view masks and region of interest
they share, `partition` the partitions of a job, `dag` the Ray task graph over the steps,
`runner` the driver that connects to Ray and follows one job, and `export` the job store's
export formats. Nothing here knows about HTTP, training or the command line."""
