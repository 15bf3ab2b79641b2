"""The run log: the MCAP writer and reader, the channels' schemas, the run's metadata, replay and
exports."""
