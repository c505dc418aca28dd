from gazetable.cli.main import main

main()
