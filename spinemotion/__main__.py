from spinemotion.cli import main

main()
