"""One module per ``bpe-mav`` subcommand: ``add(sub)`` registers its parser, whose
``func`` runs it; ``args`` holds the argument types and flag groups they share."""
