# PLACEHOLDER: filled in by the plant/controller/tuner work.
# Created empty so the workspace builds; setup.py fails the build if a listed config file is missing.
{}
