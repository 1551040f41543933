# engine=ray: matching, the refiner's features and refinement chunks run as tasks of Ray actors
# (docs/cluster.md); pairs, mapping, bundle and topology adjustment stay in this process. The model
# is the one engine=local builds. Images, output and match_cache must be on a filesystem every node sees.
name: ray
address: null            # null: start a local Ray on this machine (ray.init()); auto: the cluster this node
                         # joined (ray start); ray://HOST:10001: a remote cluster's client port
num_workers: 2           # actors per stage; each loads the matcher / the refiner once
num_cpus_per_worker: 1   # Ray CPUs each actor takes (its torch threads)
num_gpus_per_worker: 0   # Ray GPUs each actor takes; > 0: the matcher and the refiner run on cuda there
chunk_pairs: 16          # pairs per matching task (whole batches of matcher.batch_size)
