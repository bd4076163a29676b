from services.design_optimiser.service import main

main()
