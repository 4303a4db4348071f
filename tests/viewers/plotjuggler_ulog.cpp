// Reads a ULog with PlotJuggler's own ULog parser (plotjuggler_plugins/DataLoadULog/ulog_parser.cpp of a
// PlotJuggler checkout, compiled beside this file by tests/test_viewers.py; QDebug stubbed: the
// parser includes it but logs nothing) and prints what PlotJuggler would plot: every topic, its
// sample count and time span, each field's first and last value, the parameters and logged messages.
#include "ulog_parser.h"
#include <fstream>
#include <iostream>
#include <vector>
int main(int argc, char** argv) {
  std::ifstream f(argv[1], std::ios::binary);
  std::vector<char> buf((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  ULogParser::DataStream ds(buf.data(), buf.size());
  ULogParser parser(ds);
  for (auto& [name, ts] : parser.getTimeseriesMap()) {
    size_t n = ts.timestamps.size();
    double t0 = n && ts.timestamps.front() ? *ts.timestamps.front() * 1e-6 : -1;
    double t1 = n && ts.timestamps.back() ? *ts.timestamps.back() * 1e-6 : -1;
    std::cout << "topic " << name << " n=" << n << " t=" << t0 << ".." << t1 << "\n";
    for (auto& [field, v] : ts.data)
      if (!v.empty()) std::cout << "  " << field << " " << v.front() << " " << v.back() << "\n";
  }
  for (auto& p : parser.getParameters())
    std::cout << "param " << p.name << " "
              << (p.val_type == ULogParser::INT32 ? double(p.value.val_int) : double(p.value.val_real)) << "\n";
  for (auto& m : parser.getLogs())
    std::cout << "log " << m.level << " " << m.timestamp * 1e-6 << " " << m.msg << "\n";
  std::cout << "params " << parser.getParameters().size() << " info " << parser.getInfo().size()
            << " logs " << parser.getLogs().size() << "\n";
}
