"""`rigd` subcommands of the rig package (capture, finetune)."""
