# Slurm cluster jobs through submitit (documented; the plugin is not a dependency):
#   pip install hydra-submitit-launcher==1.2.0
#   python eval.py -m hydra/launcher=submitit_slurm hydra.launcher.partition=gpu \
#     dataset=eth3d dataset.root=/data/eth3d benchmark.only=courtyard,kicker,office
# One job per scene; SfM runs land in the shared benchmark.runs_dir, so a final plain run with the
# same options (without benchmark.only) reuses them all and writes the combined table.
# Only the usual fields are set here: the file is merged onto the plugin's SlurmQueueConf schema of
# the same name, so every other field (qos, account, gres, additional_parameters, ...) keeps the
# plugin's default and can be set as hydra.launcher.<field>=... .
_target_: hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher
submitit_folder: ${hydra.sweep.dir}/.submitit/%j
timeout_min: 240
cpus_per_task: 8
gpus_per_node: 1
tasks_per_node: 1
mem_gb: 64
nodes: 1
name: ${hydra.job.name}
partition: null
