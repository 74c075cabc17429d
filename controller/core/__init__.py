"""What every process shares: messages, the trial's contract, the tables, the configuration."""
