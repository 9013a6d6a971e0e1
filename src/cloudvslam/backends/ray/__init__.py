"""The Ray cluster transport: one search actor per node, cloud-side extraction, deployment,
connection and status. Importing this package imports Ray."""
