# Parallel sweep jobs on this machine (pip install hydra-joblib-launcher==1.2.0; see conf/eval.yaml).
#   python eval.py -m hydra/launcher=joblib quantization.r=8,4
#   python eval.py -m hydra/launcher=joblib benchmark.only=temple_sparse,mobilebrick,lund_door ...
# (one job per scene; the SfM runs land in the shared benchmark.runs_dir, so a final plain
#  `python eval.py ...` with the same options reuses all of them and writes the combined table).
# Each job runs COLMAP and torch with all cores unless told otherwise: set num_threads accordingly.
_target_: hydra_plugins.hydra_joblib_launcher.joblib_launcher.JoblibLauncher
n_jobs: 2              # concurrent jobs (-1: one per CPU)
backend: null          # inferred from prefer / require
prefer: processes      # loky worker processes
require: null
verbose: 0
timeout: null
pre_dispatch: 2*n_jobs
batch_size: auto
temp_folder: null
max_nbytes: null
mmap_mode: r
