"""The FFB6D network, losses, voting, fitting, metrics and trainer."""
