from launcher.hp_run import cli

cli()
