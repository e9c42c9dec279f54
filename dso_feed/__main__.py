"""python -m dso_feed"""

from dso_feed.main import main

main()
