"""The second paper: hybrid (linear + GP) feed-drive model and robust inversion-based feedforward."""
