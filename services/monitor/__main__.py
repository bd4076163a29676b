from services.monitor.cli import main

main()
