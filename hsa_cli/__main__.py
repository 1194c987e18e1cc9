from hsa_cli.cli.app import main

main()
