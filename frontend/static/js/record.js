// The record page: <wasd-recorder> and <welfare-meter>.
import "./welfare.js";
import "./recorder.js";
import {pageData} from "./api.js";

const data = pageData();

// A phone or tablet without a mouse (coarse pointer only, no hover) most likely has no
// keyboard either; say so before someone taps the view and wonders why nothing moves.
const touchOnly = matchMedia("(pointer: coarse)").matches && !matchMedia("(any-pointer: fine)").matches;
document.querySelector("[data-recorder-needs-keyboard]").hidden = !touchOnly;
if (touchOnly) {
  // "Click here (or press Enter)" means nothing on a phone, and a tap alone would start
  // episodes nobody can steer.
  document.querySelector("[data-recorder-prompt] strong").textContent =
    "Connect a keyboard, then tap here to start.";
}
if (data.welfare?.over_cap) {
  customElements.whenDefined("wasd-recorder").then(() => {
    document.querySelector("wasd-recorder").block(
      "You have reached today's working limit; recording is closed until tomorrow.");
  });
}
