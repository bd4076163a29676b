from services.learner.service import main

main()
