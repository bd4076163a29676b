from services.loadgen.service import main

main()
