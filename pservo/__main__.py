from pservo.cli.main import main

main()
