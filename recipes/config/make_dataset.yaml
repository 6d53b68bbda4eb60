# recipes/make_dataset.py: scripted-behaviour offline dataset in DSRL's HDF5 layout.
task: PointGoal1          # PointGoal1 | PointGoal2 | CarGoal1 | CarGoal2
episodes: 200             # number of 1000-step episodes
workers: 2                # worker processes (the dataset does not depend on this)
seed: 0                   # dataset seed: same seed, same dataset
max_steps: null           # cut episodes shorter (demos/tests); null = the task's 1000 steps
out_dir: data             # where the HDF5 file, summary JSON and scatter PNG go
compression: gzip         # HDF5 compression, as DSRL's files (null for none)
progress: true            # tqdm progress bar over episodes

hydra:
  run:
    dir: outputs/make_dataset/${task}/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
