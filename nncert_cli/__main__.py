from nncert_cli.cli.main import main

main()
