# One generation of the genetic-algorithm tuner.

std_msgs/Header header
string surface                        # surface being tuned
uint32 generation                     # 1-based generation index
uint32 generations_total
float64 best_fitness                  # best (smallest) fitness so far, m for distance fitness
float64 mean_fitness                  # mean fitness of this generation
string[] gain_names                   # e.g. [k1_mps2, release_delay_s]
float64[] best_gains                  # best candidate, in gain_names order
uint32 population_size
float64[] population                  # row-major population_size x len(gain_names)
float64[] fitness                     # one per candidate
float64 elapsed_s                     # wall time since the GA started
float64 train_fitness                 # best candidate's fitness on the training scenarios
float64 test_fitness                  # its fitness on the held-out test scenarios (NaN: none)
float64 remaining_s                   # expected wall time left for this surface
