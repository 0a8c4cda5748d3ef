# Entry config of examples/dreamer_dmwm.py: the typed schema, a preset, then command-line overrides.
defaults:
  - train_schema
  - preset: cpu
  - _self_

hydra:
  run:
    # a fresh run's dir; a resume= keeps Hydra's record in <resume>/resumes/<time>
    dir: ${dmwm_output_dir:${resume},'runs/${env}/${algo}/seed${seed}_${now:%Y%m%d-%H%M%S}',${now:%Y%m%d-%H%M%S}}
  sweep:
    dir: multirun/${now:%Y%m%d-%H%M%S}
    subdir: ${hydra.job.num}_${hydra.job.override_dirname}
  # Hydra would write .hydra/ before the script can refuse a fresh run into a dir that holds
  # one (overwriting that run's record); the script writes it once the run dir is checked
  output_subdir: null
  job:
    chdir: false
