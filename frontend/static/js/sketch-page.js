// The sketch page: <reward-sketch> and <welfare-meter>.
import "./welfare.js";
import "./sketch.js";
