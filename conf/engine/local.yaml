# engine=local (default): matching, the refiner's features and refinement run in this process.
name: local
