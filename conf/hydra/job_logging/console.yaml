# Hydra's default logging without its log file: sfm.py writes <output>/sfm.log itself, once it
# holds the output folder's lock (a refused second run must not touch the folder).
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
root:
  level: INFO
  handlers: [console]

disable_existing_loggers: false
