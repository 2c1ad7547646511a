from moddec.cli import main

main()
